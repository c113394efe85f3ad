// The state layout, defined once. Fusion code uses these offsets, never bare indices.
//
//   x = [ q (N) | qdot (N) | b_g (N) | k_g (N) | phi (N) ]
//   q      joint angles, rad: q_1 is link 1 to the base x axis, q_i link i relative to link i-1
//   qdot   joint rates, rad/s
//   b_g    gyroscope z-axis biases, rad/s (held at 0 with zero covariance when not estimated)
//   k_g    gyroscope z-axis scale-factor errors, dimensionless: z = (1 + k_g) omega + b_g (held at
//          0 with zero covariance when not estimated)
//   phi    stochastic clones of the absolute link angles theta_i at the previous magnetometer
//          sample, rad (used only by the previous-step magnetometer reference)
#pragma once

namespace linkfuse::est {

template <int N>
struct StateLayout {
  static_assert(N >= 1, "at least one link");
  static constexpr int kLinks = N;
  static constexpr int kAngle = 0;
  static constexpr int kRate = N;
  static constexpr int kGyroBias = 2 * N;
  static constexpr int kGyroScale = 3 * N;
  static constexpr int kClone = 4 * N;
  static constexpr int kDyn = 2 * N;  // the part the process model moves: [q; qdot]
  static constexpr int kDim = 5 * N;

  static constexpr int angle(int i) { return kAngle + i; }
  static constexpr int rate(int i) { return kRate + i; }
  static constexpr int gyroBias(int i) { return kGyroBias + i; }
  static constexpr int gyroScale(int i) { return kGyroScale + i; }
  static constexpr int clone(int i) { return kClone + i; }
};

}  // namespace linkfuse::est
