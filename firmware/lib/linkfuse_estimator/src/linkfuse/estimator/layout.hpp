// The state layout, defined once. Fusion code uses these offsets, never bare indices.
//
//   x = [ q (N) | qdot (N) | b_g (N) | k_g (N, only with kScale) | phi (N) ]
//   q      joint angles, rad: q_1 is link 1 to the base x axis, q_i link i relative to link i-1
//   qdot   joint rates, rad/s
//   b_g    gyroscope z-axis biases, rad/s (held at 0 with zero covariance when not estimated)
//   k_g    gyroscope z-axis scale-factor errors, dimensionless: z = (1 + k_g) omega + b_g. A
//          compile-time option (kScale): the 5N-state filter costs ~60 % more per step than the
//          4N one, and the benchmark does not justify the states on the sled rig (docs/accuracy).
//   phi    stochastic clones of the absolute link angles theta_i at the previous magnetometer
//          sample, rad (used only by the previous-step magnetometer reference)
#pragma once

namespace linkfuse::est {

template <int N, bool kScale = false>
struct StateLayout {
  static_assert(N >= 1, "at least one link");
  static constexpr int kLinks = N;
  static constexpr bool kHasScale = kScale;
  static constexpr int kAngle = 0;
  static constexpr int kRate = N;
  static constexpr int kGyroBias = 2 * N;
  static constexpr int kGyroScale = 3 * N;  // valid only if kScale
  static constexpr int kClone = kScale ? 4 * N : 3 * N;
  static constexpr int kDyn = 2 * N;  // the part the process model moves: [q; qdot]
  static constexpr int kDim = kScale ? 5 * N : 4 * N;

  static constexpr int angle(int i) { return kAngle + i; }
  static constexpr int rate(int i) { return kRate + i; }
  static constexpr int gyroBias(int i) { return kGyroBias + i; }
  static constexpr int gyroScale(int i) { return kGyroScale + i; }  // only if kScale
  static constexpr int clone(int i) { return kClone + i; }
};

// The layout of a state vector of dimension D for N links (the models take it from x's size).
template <int N, int D>
using LayoutOfDim = StateLayout<N, D == 5 * N>;

}  // namespace linkfuse::est
