// Rigid-body kinematics of a 3D chain, written once for any scalar T (double, float, or
// Dual<S, K> to get the Jacobian by forward-mode differentiation).
//
// For a link c with joint j from parent p (everything in world axes, R_J = R_p R_parent_joint):
//   joint position     r_j   = R_p pos_parent
//   joint acceleration a_j   = a_p + alpha_p x r_j + omega_p x (omega_p x r_j)
//   relative rate      u     (joint axes; hinge a1 qd, two-axis a1 qd1 + E1 a2 qd2, ball Phi w)
//   its derivative     u'    (joint axes; hinge a1 qdd, two-axis a1 qdd1 + E1 a2 qdd2
//                             + qd1 qd2 a1 x (E1 a2), ball Phi w')
//   omega_c = omega_p + R_J u
//   alpha_c = alpha_p + omega_p x (R_J u) + R_J u'
//   R_c     = R_J Phi,   a_c = a_j  (the child's origin is its proximal joint)
// and for a sensor at r in link c: a = a_c + alpha_c x R_c r + omega_c x (omega_c x R_c r); the
// gyro reads R_s^T R_c^T omega_c, the accelerometer R_s^T R_c^T (a - g_world).
// (The derivative of the ball's u = Phi w is Phi [w]x w + Phi w' = Phi w'.)
#pragma once

#include <cmath>

#include "spec.hpp"

namespace linkfuse::est::c3d {

inline constexpr double kGravity = 9.80665;

template <typename T>
struct V3 {
  T x, y, z;
};
template <typename T>
struct M3 {
  T m[3][3];
};

template <typename T>
inline V3<T> operator+(const V3<T>& a, const V3<T>& b) {
  return {a.x + b.x, a.y + b.y, a.z + b.z};
}
template <typename T>
inline V3<T> operator-(const V3<T>& a, const V3<T>& b) {
  return {a.x - b.x, a.y - b.y, a.z - b.z};
}
template <typename T, typename U>
inline V3<T> scale(const U& s, const V3<T>& a) {
  return {s * a.x, s * a.y, s * a.z};
}
template <typename T>
inline V3<T> cross(const V3<T>& a, const V3<T>& b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
template <typename T>
inline V3<T> mul(const M3<T>& r, const V3<T>& v) {
  return {r.m[0][0] * v.x + r.m[0][1] * v.y + r.m[0][2] * v.z, r.m[1][0] * v.x + r.m[1][1] * v.y + r.m[1][2] * v.z,
          r.m[2][0] * v.x + r.m[2][1] * v.y + r.m[2][2] * v.z};
}
template <typename T>
inline V3<T> mulT(const M3<T>& r, const V3<T>& v) {  // r^T v
  return {r.m[0][0] * v.x + r.m[1][0] * v.y + r.m[2][0] * v.z, r.m[0][1] * v.x + r.m[1][1] * v.y + r.m[2][1] * v.z,
          r.m[0][2] * v.x + r.m[1][2] * v.y + r.m[2][2] * v.z};
}
template <typename T>
inline M3<T> mul(const M3<T>& a, const M3<T>& b) {
  M3<T> r;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r.m[i][j] = a.m[i][0] * b.m[0][j] + a.m[i][1] * b.m[1][j] + a.m[i][2] * b.m[2][j];
  return r;
}

// Products with constant (plain-scalar) factors: a Dual times a plain number costs K operations,
// a Dual times a lifted constant 3K, so the rig's fixed geometry stays plain.
template <typename T, typename S>
inline V3<T> mul(const M3<T>& r, const Vec3<S>& v) {
  return {r.m[0][0] * v.x() + r.m[0][1] * v.y() + r.m[0][2] * v.z(), r.m[1][0] * v.x() + r.m[1][1] * v.y() + r.m[1][2] * v.z(),
          r.m[2][0] * v.x() + r.m[2][1] * v.y() + r.m[2][2] * v.z()};
}
template <typename T, typename S>
inline M3<T> mul(const M3<T>& a, const Mat3<S>& b) {
  M3<T> r;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r.m[i][j] = a.m[i][0] * b(0, j) + a.m[i][1] * b(1, j) + a.m[i][2] * b(2, j);
  return r;
}
template <typename T, typename S>
inline M3<T> mul(const Mat3<S>& a, const M3<T>& b) {
  M3<T> r;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r.m[i][j] = a(i, 0) * b.m[0][j] + a(i, 1) * b.m[1][j] + a(i, 2) * b.m[2][j];
  return r;
}
template <typename T, typename S>
inline V3<T> mulT(const Mat3<S>& r, const V3<T>& v) {  // r^T v
  return {r(0, 0) * v.x + r(1, 0) * v.y + r(2, 0) * v.z, r(0, 1) * v.x + r(1, 1) * v.y + r(2, 1) * v.z,
          r(0, 2) * v.x + r(1, 2) * v.y + r(2, 2) * v.z};
}
template <typename T, typename S>
inline V3<T> scale(const T& s, const Vec3<S>& a) {
  return {s * a.x(), s * a.y(), s * a.z()};
}
template <typename T, typename S>
inline V3<T> cross(const Vec3<S>& a, const V3<T>& b) {
  return {a.y() * b.z - a.z() * b.y, a.z() * b.x - a.x() * b.z, a.x() * b.y - a.y() * b.x};
}

// Constant (plain-scalar) Eigen values lifted into T.
template <typename T, typename S>
inline V3<T> lift(const Vec3<S>& v) {
  return {T(v.x()), T(v.y()), T(v.z())};
}
template <typename T, typename S>
inline M3<T> lift(const Mat3<S>& r) {
  M3<T> o;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) o.m[i][j] = T(r(i, j));
  return o;
}

// Exp(theta a) for a constant unit axis a (Rodrigues).
template <typename T, typename S>
inline M3<T> axisAngle(const Vec3<S>& a, const T& theta) {
  using std::cos;
  using std::sin;
  const T c = cos(theta), s = sin(theta);
  const T one_c = T(S(1)) - c;
  const S x = a.x(), y = a.y(), z = a.z();
  M3<T> r;
  r.m[0][0] = c + (x * x) * one_c;
  r.m[0][1] = (x * y) * one_c - z * s;
  r.m[0][2] = (x * z) * one_c + y * s;
  r.m[1][0] = (y * x) * one_c + z * s;
  r.m[1][1] = c + (y * y) * one_c;
  r.m[1][2] = (y * z) * one_c - x * s;
  r.m[2][0] = (z * x) * one_c - y * s;
  r.m[2][1] = (z * y) * one_c + x * s;
  r.m[2][2] = c + (z * z) * one_c;
  return r;
}

// Phi_hat (I + [delta]x): the ball joint's rotation to first order in its error state, which is
// all a Jacobian at delta = 0 needs (the value at delta = 0 is exact).
template <typename T, typename S>
inline M3<T> ballRotation(const Mat3<S>& phi_hat, const V3<T>& delta) {
  M3<T> e;
  e.m[0][0] = T(S(1));
  e.m[0][1] = -delta.z;
  e.m[0][2] = delta.y;
  e.m[1][0] = delta.z;
  e.m[1][1] = T(S(1));
  e.m[1][2] = -delta.x;
  e.m[2][0] = -delta.y;
  e.m[2][1] = delta.x;
  e.m[2][2] = T(S(1));
  return mul(phi_hat, e);
}

// One joint's coordinates as T: position q (hinge/two-axis angles, ball error delta), rate qd
// (hinge/two-axis angle rates, ball relative rate in child axes) and acceleration qdd.
template <typename T>
struct JointCoords {
  V3<T> q, qd, qdd;  // unused components are zero
};

// A link's motion in world axes.
template <typename T>
struct LinkMotion {
  M3<T> R;
  V3<T> pos, omega, alpha, accel_origin;  // pos: the origin (proximal joint), m
  V3<T> vel_origin{T(0), T(0), T(0)};      // velocity of the origin (zero for the reference)
};

template <typename T, typename S>
inline LinkMotion<T> referenceMotion(const ReferenceMotion<S>& ref) {
  LinkMotion<T> m;
  m.R = lift<T>(ref.R_world_ref);
  m.pos = lift<T>(ref.pos_m);
  m.omega = lift<T>(ref.omega_rad_s);
  m.alpha = lift<T>(ref.alpha_rad_s2);
  m.accel_origin = lift<T>(ref.accel_m_s2);
  return m;
}

// The child's motion from its parent's through joint js (ball_hat: the ball's Phi_hat).
template <typename T, typename S>
inline LinkMotion<T> childMotion(const LinkMotion<T>& p, const JointSpec<S>& js, const Mat3<S>& ball_hat,
                                 const JointCoords<T>& c) {
  const V3<T> r = mul(p.R, js.pos_parent_m);
  LinkMotion<T> o;
  o.pos = p.pos + r;
  o.vel_origin = p.vel_origin + cross(p.omega, r);
  o.accel_origin = p.accel_origin + cross(p.alpha, r) + cross(p.omega, cross(p.omega, r));
  const M3<T> RJ = mul(p.R, js.R_parent_joint);
  M3<T> phi;
  V3<T> u, ud;
  const Vec3<S>& a1 = js.axis1;
  switch (js.type) {
    case JointType::kHinge:
      phi = axisAngle(js.axis1, c.q.x);
      u = scale(c.qd.x, a1);
      ud = scale(c.qdd.x, a1);
      break;
    case JointType::kTwoAxis: {
      const M3<T> e1 = axisAngle(js.axis1, c.q.x);
      phi = mul(e1, axisAngle(js.axis2, c.q.y));
      const V3<T> e1a2 = mul(e1, js.axis2);
      u = scale(c.qd.x, a1) + scale(c.qd.y, e1a2);
      ud = scale(c.qdd.x, a1) + scale(c.qdd.y, e1a2) + scale(c.qd.x * c.qd.y, cross(a1, e1a2));
      break;
    }
    case JointType::kBall:
    default:
      phi = ballRotation(ball_hat, c.q);
      u = mul(phi, c.qd);
      ud = mul(phi, c.qdd);
      break;
  }
  const V3<T> rel = mul(RJ, u);
  o.omega = p.omega + rel;
  o.alpha = p.alpha + cross(p.omega, rel) + mul(RJ, ud);
  o.R = mul(RJ, phi);
  return o;
}

// What an IMU at pos (link axes, R_link_sensor) on a link with motion m reads, without noise or
// bias: gyro (rad/s) and specific force (m/s^2), sensor axes. dyn_scale < 1 shrinks the motion
// part of the specific force (the quasi-static mode's inclination model; 1 = full kinematics).
template <typename T, typename S>
inline void imuReading(const LinkMotion<T>& m, const ImuSpec<S>& imu, V3<T>& gyro, V3<T>& accel,
                       S dyn_scale = S(1)) {
  const V3<T> r = mul(m.R, imu.pos_link_m);
  V3<T> a = m.accel_origin + cross(m.alpha, r) + cross(m.omega, cross(m.omega, r));
  if (dyn_scale != S(1)) a = scale(dyn_scale, a);
  const V3<T> g{T(S(0)), T(S(0)), T(S(-kGravity))};
  gyro = mulT(imu.R_link_sensor, mulT(m.R, m.omega));
  accel = mulT(imu.R_link_sensor, mulT(m.R, a - g));
}

}  // namespace linkfuse::est::c3d
