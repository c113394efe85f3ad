// Fixed-size aliases used by the estimator. Everything is sized at compile time: no heap.
#pragma once

// Coefficient-based products for every size the filter uses (up to 36x36): Eigen's blocked GEMM
// path carries a heap fallback that links malloc into MCU images even though fixed sizes never
// reach it (checked with arm-none-eabi-nm, see DEVELOPERS.md). Must be seen before Eigen's own
// headers: the build flags set it too.
#ifndef EIGEN_GEMM_TO_COEFFBASED_THRESHOLD
#define EIGEN_GEMM_TO_COEFFBASED_THRESHOLD 200
#endif
#include <Eigen/Core>

namespace linkfuse::est {

template <typename S, int R, int C>
using Mat = Eigen::Matrix<S, R, C>;
template <typename S, int R>
using Vec = Eigen::Matrix<S, R, 1>;
template <typename S>
using Vec2 = Eigen::Matrix<S, 2, 1>;
template <typename S>
using Vec3 = Eigen::Matrix<S, 3, 1>;
template <typename S>
using Mat2 = Eigen::Matrix<S, 2, 2>;
template <typename S>
using Mat3 = Eigen::Matrix<S, 3, 3>;

// 2D rotation R(theta): maps link-frame components to world-frame components.
template <typename S>
inline Mat2<S> rot2(S theta_rad) {
  using std::cos;
  using std::sin;
  const S c = cos(theta_rad), s = sin(theta_rad);
  Mat2<S> r;
  r << c, -s, s, c;
  return r;
}

// d/dtheta of R(theta)^T, i.e. of the world-to-link rotation.
template <typename S>
inline Mat2<S> drot2T(S theta_rad) {
  using std::cos;
  using std::sin;
  const S c = cos(theta_rad), s = sin(theta_rad);
  Mat2<S> r;
  r << -s, c, -c, -s;
  return r;
}

// Wraps an angle to (-pi, pi].
template <typename S>
inline S wrapPi(S a_rad) {
  using std::atan2;
  using std::cos;
  using std::sin;
  return atan2(sin(a_rad), cos(a_rad));
}

}  // namespace linkfuse::est
