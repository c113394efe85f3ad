// Forward-mode automatic differentiation with a fixed number of directions, for the 3D chain's
// measurement Jacobians (chain3d/kinematics.hpp).
//
// Why not hand-derived Jacobians as in the planar filter: a 3D tree with hinge, two-axis and ball
// joints has a different chain of products for every sensor, and a reference link that moves; the
// derivative of each product is mechanical and easy to get wrong by hand. Forward mode carries the
// derivative along every operation of the one kinematics function that computes the prediction, so
// prediction and Jacobian cannot disagree. The directions are only the states on the sensor's path
// to the reference (at most kMaxPathDof joint coordinates, their rates and accelerations), not the
// whole state. Tests check the result against central finite differences of the same function in
// double (test_chain3d.cpp).
//
// Heap-free: the derivative part is a std::array sized at compile time; n_active bounds the work.
#pragma once

#include <array>
#include <cmath>

namespace linkfuse::est::c3d {

template <typename S, int K>
struct Dual {
  S v = S(0);
  std::array<S, K> d{};

  Dual() = default;
  Dual(S value) : v(value) {}  // NOLINT: constants mix freely with duals
  static Dual variable(S value, int k) {
    Dual x(value);
    x.d[k] = S(1);
    return x;
  }
};

template <typename S, int K>
inline Dual<S, K> operator+(const Dual<S, K>& a, const Dual<S, K>& b) {
  Dual<S, K> r(a.v + b.v);
  for (int k = 0; k < K; ++k) r.d[k] = a.d[k] + b.d[k];
  return r;
}
template <typename S, int K>
inline Dual<S, K> operator-(const Dual<S, K>& a, const Dual<S, K>& b) {
  Dual<S, K> r(a.v - b.v);
  for (int k = 0; k < K; ++k) r.d[k] = a.d[k] - b.d[k];
  return r;
}
template <typename S, int K>
inline Dual<S, K> operator-(const Dual<S, K>& a) {
  Dual<S, K> r(-a.v);
  for (int k = 0; k < K; ++k) r.d[k] = -a.d[k];
  return r;
}
template <typename S, int K>
inline Dual<S, K> operator*(const Dual<S, K>& a, const Dual<S, K>& b) {
  Dual<S, K> r(a.v * b.v);
  for (int k = 0; k < K; ++k) r.d[k] = a.d[k] * b.v + a.v * b.d[k];
  return r;
}
template <typename S, int K>
inline Dual<S, K> operator*(S a, const Dual<S, K>& b) {
  Dual<S, K> r(a * b.v);
  for (int k = 0; k < K; ++k) r.d[k] = a * b.d[k];
  return r;
}
template <typename S, int K>
inline Dual<S, K> operator*(const Dual<S, K>& a, S b) {
  return b * a;
}
template <typename S, int K>
inline Dual<S, K>& operator+=(Dual<S, K>& a, const Dual<S, K>& b) {
  a.v += b.v;
  for (int k = 0; k < K; ++k) a.d[k] += b.d[k];
  return a;
}
template <typename S, int K>
inline Dual<S, K> sin(const Dual<S, K>& a) {
  using std::cos;
  using std::sin;
  Dual<S, K> r(sin(a.v));
  const S c = cos(a.v);
  for (int k = 0; k < K; ++k) r.d[k] = c * a.d[k];
  return r;
}
template <typename S, int K>
inline Dual<S, K> cos(const Dual<S, K>& a) {
  using std::cos;
  using std::sin;
  Dual<S, K> r(cos(a.v));
  const S sn = -sin(a.v);
  for (int k = 0; k < K; ++k) r.d[k] = sn * a.d[k];
  return r;
}

// Value and derivative access that also works for plain scalars (the double kinematics used by
// the simulator checks and the finite-difference tests).
template <typename S>
inline S value(S x) {
  return x;
}
template <typename S, int K>
inline S value(const Dual<S, K>& x) {
  return x.v;
}

}  // namespace linkfuse::est::c3d
