// The state layout, defined once. Fusion code uses these offsets, never bare indices.
//
//   x = [ q (N) | qdot (N) | b_g (N) | k_g (N) | b_a (N) | phi (N) ]   (k_g, b_a only with kCalib)
//   q      joint angles, rad: q_1 is link 1 to the base x axis, q_i link i relative to link i-1
//   qdot   joint rates, rad/s
//   b_g    gyroscope z-axis biases, rad/s (held at 0 with zero covariance when not estimated)
//   k_g    gyroscope z-axis scale-factor errors, dimensionless: z = (1 + k_g) omega + b_g
//   b_a    accelerometer offsets along the link (link frame x), m/s^2: a_x = a_true,x + b_a
//          k_g and b_a are the self-calibration states, a compile-time option (kCalib) switched
//          per kind at run time (SensorSet::estimate_gyro_scale, estimate_accel_offset): the
//          6N-state filter costs about twice the 4N one per step, and the benchmark justifies
//          neither on the sled rig (docs/accuracy).
//   phi    stochastic clones of the absolute link angles theta_i at the previous magnetometer
//          sample, rad (previous-step reference), or the field headings psi_i (field state)
#pragma once

namespace linkfuse::est {

template <int N, bool kCalib = false>
struct StateLayout {
  static_assert(N >= 1, "at least one link");
  static constexpr int kLinks = N;
  static constexpr bool kHasCalib = kCalib;
  static constexpr int kAngle = 0;
  static constexpr int kRate = N;
  static constexpr int kGyroBias = 2 * N;
  static constexpr int kGyroScale = 3 * N;   // valid only if kCalib
  static constexpr int kAccelOffset = 4 * N; // valid only if kCalib
  static constexpr int kClone = kCalib ? 5 * N : 3 * N;
  static constexpr int kDyn = 2 * N;  // the part the process model moves: [q; qdot]
  static constexpr int kDim = kCalib ? 6 * N : 4 * N;

  static constexpr int angle(int i) { return kAngle + i; }
  static constexpr int rate(int i) { return kRate + i; }
  static constexpr int gyroBias(int i) { return kGyroBias + i; }
  static constexpr int gyroScale(int i) { return kGyroScale + i; }      // only if kCalib
  static constexpr int accelOffset(int i) { return kAccelOffset + i; }  // only if kCalib
  static constexpr int clone(int i) { return kClone + i; }
};

// The layout of a state vector of dimension D for N links (the models take it from x's size).
template <int N, int D>
using LayoutOfDim = StateLayout<N, D == 6 * N>;

}  // namespace linkfuse::est
