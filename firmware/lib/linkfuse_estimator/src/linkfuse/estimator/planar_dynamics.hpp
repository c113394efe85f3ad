// Free dynamics of a planar N-link chain on a fixed base, horizontal plane, no joint torques:
//     M(q) qdd + C(q, qd) qd + D qd = w
//
// Derivation (written here because the thesis's printed M, V (eq. 4.5) are not this):
// Work in absolute angles theta = T q (T lower-triangular ones), omega = T qd, alpha = T qdd.
// The centre of mass of link a is p_a = sum_{j<a} l_j e(theta_j) + c_a e(theta_a). Kinetic energy
//     T_kin = 1/2 sum_{a,b} Mth_ab omega_a omega_b,  Mth_ab = mu_ab cos(theta_a - theta_b)
// with mu_aa = I_a + m_a c_a^2 + l_a^2 sum_{i>a} m_i  and, for a < b,
//     mu_ab = mu_ba = l_a (m_b c_b + l_b sum_{i>b} m_i).
// Lagrange's equations in theta give  Mth alpha + G(theta, omega) = tau_theta  with
//     G_a = sum_b mu_ab sin(theta_a - theta_b) omega_b^2.
// Joint torques w map by virtual work: tau_theta = T^{-T} w, so in joint coordinates
//     (T^T Mth T) qdd + T^T G + D qd = w,   i.e.  M = T^T Mth T,  C qd = T^T G.
// For N = 2 this reproduces ../shared/docs/estimator.md (M11 = I1 + m1 c1^2 + I2 + m2(l1^2 + c2^2
// + 2 l1 c2 cos q2), C qd = [-h(2 qd1 qd2 + qd2^2), h qd1^2], h = m2 l1 c2 sin q2).
//
// Continuous Jacobian of qdd = M^{-1}(w - T^T G - D qd) (w = 0 at the linearisation point):
//     d qdd / d q  = -M^{-1} T^T (U + dG/dtheta) T,   U_ac = d(Mth alpha)_a / d theta_c
//     d qdd / d qd = -M^{-1} (T^T dG/domega T + D)
// with U_ac = mu_ac sin(theta_a - theta_c) alpha_c (a != c), U_aa = -sum_{b!=a} mu_ab s_ab alpha_b.
#pragma once

#include <cmath>

#include "layout.hpp"
#include "linalg.hpp"
#include "params.hpp"

namespace linkfuse::est {

template <int N, typename S>
struct ChainCoefficients {
  Mat<S, N, N> mu;       // see header comment
  Vec<S, N> damping;     // D diagonal, N m s/rad

  void setup(const Params<N, S>& p) {
    for (int a = 0; a < N; ++a) {
      S outboard = S(0);  // sum_{i>a} m_i
      for (int i = a + 1; i < N; ++i) outboard += p.links[i].mass_kg;
      const auto& la = p.links[a];
      mu(a, a) = la.inertia_kg_m2 + la.mass_kg * la.com_m * la.com_m + la.length_m * la.length_m * outboard;
      for (int b = a + 1; b < N; ++b) {
        S out_b = S(0);
        for (int i = b + 1; i < N; ++i) out_b += p.links[i].mass_kg;
        const auto& lb = p.links[b];
        mu(a, b) = la.length_m * (lb.mass_kg * lb.com_m + lb.length_m * out_b);
        mu(b, a) = mu(a, b);
      }
      damping(a) = la.damping_N_m_s;
    }
  }
};

// theta = T q: absolute angles as running sums.
template <int N, typename S>
inline Vec<S, N> cumulative(const Vec<S, N>& q) {
  Vec<S, N> t;
  S acc = S(0);
  for (int i = 0; i < N; ++i) {
    acc += q(i);
    t(i) = acc;
  }
  return t;
}

// T^T v: reverse running sums.
template <int N, typename S>
inline Vec<S, N> cumulativeT(const Vec<S, N>& v) {
  Vec<S, N> r;
  S acc = S(0);
  for (int i = N - 1; i >= 0; --i) {
    acc += v(i);
    r(i) = acc;
  }
  return r;
}

// T^T X T for a square matrix X (joint-space image of an absolute-angle matrix).
template <int N, typename S>
inline Mat<S, N, N> congruenceT(const Mat<S, N, N>& x) {
  // (X T)_{:,k} = sum_{c>=k} X_{:,c};  (T^T Y)_{k,:} = sum_{a>=k} Y_{a,:}
  Mat<S, N, N> y;
  for (int a = 0; a < N; ++a) {
    S acc = S(0);
    for (int k = N - 1; k >= 0; --k) {
      acc += x(a, k);
      y(a, k) = acc;
    }
  }
  Mat<S, N, N> r;
  for (int k = 0; k < N; ++k) {
    S acc = S(0);
    for (int a = N - 1; a >= 0; --a) {
      acc += y(a, k);
      r(a, k) = acc;
    }
  }
  return r;
}

template <int N, typename S>
inline Mat<S, N, N> massMatrix(const ChainCoefficients<N, S>& cf, const Vec<S, N>& q) {
  const Vec<S, N> th = cumulative<N, S>(q);
  Mat<S, N, N> mth;
  for (int a = 0; a < N; ++a)
    for (int b = 0; b < N; ++b) mth(a, b) = cf.mu(a, b) * std::cos(th(a) - th(b));
  return congruenceT<N, S>(mth);
}

// Kinetic energy 1/2 qd^T M qd (J) and angular momentum about the base joint (kg m^2/s), which is
// dT/dqd_1 = (M qd)_1 because q_1 is cyclic.
template <int N, typename S>
inline void energyMomentum(const ChainCoefficients<N, S>& cf, const Vec<S, N>& q,
                           const Vec<S, N>& qd, S& energy_J, S& momentum_kg_m2_s) {
  const Mat<S, N, N> m = massMatrix<N, S>(cf, q);
  const Vec<S, N> p = m * qd;
  energy_J = S(0.5) * qd.dot(p);
  momentum_kg_m2_s = p(0);
}

template <int N, typename S>
struct DynamicsEval {
  Vec<S, N> qdd;           // rad/s^2
  Mat<S, N, N> L;          // Cholesky factor of M(q)
  Mat<S, 2 * N, 2 * N> A;  // d[qd; qdd]/d[q; qd]
  bool ok = false;
};

// Evaluates qdd (w = 0) and, if want_jacobian, the continuous Jacobian A.
template <int N, typename S>
inline void evalDynamics(const ChainCoefficients<N, S>& cf, const Vec<S, N>& q,
                         const Vec<S, N>& qd, bool want_jacobian, DynamicsEval<N, S>& out) {
  const Vec<S, N> th = cumulative<N, S>(q);
  const Vec<S, N> om = cumulative<N, S>(qd);
  // cos/sin(theta_a - theta_b) from N sines and cosines instead of N^2 (trig dominates on MCUs).
  Vec<S, N> c1, s1;
  for (int a = 0; a < N; ++a) {
    c1(a) = std::cos(th(a));
    s1(a) = std::sin(th(a));
  }
  Mat<S, N, N> cth, sth;
  for (int a = 0; a < N; ++a)
    for (int b = 0; b < N; ++b) {
      cth(a, b) = c1(a) * c1(b) + s1(a) * s1(b);
      sth(a, b) = s1(a) * c1(b) - c1(a) * s1(b);
    }
  Mat<S, N, N> mth = cf.mu.cwiseProduct(cth);
  Vec<S, N> g;  // G_a = sum_b mu_ab s_ab omega_b^2
  for (int a = 0; a < N; ++a) {
    S v = S(0);
    for (int b = 0; b < N; ++b) v += cf.mu(a, b) * sth(a, b) * om(b) * om(b);
    g(a) = v;
  }
  out.L = congruenceT<N, S>(mth);
  out.ok = choleskyInPlace<S, N>(out.L);
  if (!out.ok) return;
  // qdd = M^{-1}(-T^T G - D qd)
  Mat<S, N, 1> rhs = -(cumulativeT<N, S>(g) + cf.damping.cwiseProduct(qd));
  choleskySolveInPlace<S, N, 1>(out.L, rhs);
  out.qdd = rhs;
  if (!want_jacobian) return;

  const Vec<S, N> al = cumulative<N, S>(out.qdd);
  Mat<S, N, N> dq_th, dw_th;  // in absolute coordinates, before the T congruence
  for (int a = 0; a < N; ++a) {
    S u_aa = S(0), gth_aa = S(0);
    for (int c = 0; c < N; ++c) {
      if (c == a) continue;
      const S mu = cf.mu(a, c);
      // U_ac + dG_a/dtheta_c
      dq_th(a, c) = mu * sth(a, c) * al(c) - mu * cth(a, c) * om(c) * om(c);
      u_aa -= mu * sth(a, c) * al(c);
      gth_aa += mu * cth(a, c) * om(c) * om(c);
      dw_th(a, c) = S(2) * mu * sth(a, c) * om(c);
    }
    dq_th(a, a) = u_aa + gth_aa;
    dw_th(a, a) = S(0);
  }
  Mat<S, N, N> jq = -congruenceT<N, S>(dq_th);
  Mat<S, N, N> jw = -congruenceT<N, S>(dw_th);
  jw.diagonal() -= cf.damping;
  choleskySolveInPlace<S, N, N>(out.L, jq);
  choleskySolveInPlace<S, N, N>(out.L, jw);
  out.A.setZero();
  out.A.template block<N, N>(0, N).setIdentity();
  out.A.template block<N, N>(N, 0) = jq;
  out.A.template block<N, N>(N, N) = jw;
}

// One RK4 step of the free dynamics over dt, with its Jacobian Phi = d z_{k+1} / d z_k
// (chain rule through the four stages) and, optionally, the Cholesky factor of M at z_k.
template <int N, typename S>
struct Rk4Result {
  Vec<S, 2 * N> z;
  Mat<S, 2 * N, 2 * N> Phi;
  Mat<S, N, N> L0;  // Cholesky of M(q_k)
  bool ok = false;
};

template <int N, typename S>
inline void rk4Step(const ChainCoefficients<N, S>& cf, const Vec<S, 2 * N>& z0, S dt_s,
                    Rk4Result<N, S>& out) {
  using Z = Vec<S, 2 * N>;
  using J = Mat<S, 2 * N, 2 * N>;
  DynamicsEval<N, S> ev;
  auto f = [&](const Z& z, Z& zdot, J& a) -> bool {
    evalDynamics<N, S>(cf, z.template head<N>(), z.template tail<N>(), true, ev);
    if (!ev.ok) return false;
    zdot.template head<N>() = z.template tail<N>();
    zdot.template tail<N>() = ev.qdd;
    a = ev.A;
    return true;
  };
  Z k1, k2, k3, k4;
  J a1, a2, a3, a4;
  const J eye = J::Identity();
  out.ok = false;
  if (!f(z0, k1, a1)) return;
  out.L0 = ev.L;
  const J d1 = a1;
  if (!f(z0 + S(0.5) * dt_s * k1, k2, a2)) return;
  const J d2 = a2 * (eye + S(0.5) * dt_s * d1);
  if (!f(z0 + S(0.5) * dt_s * k2, k3, a3)) return;
  const J d3 = a3 * (eye + S(0.5) * dt_s * d2);
  if (!f(z0 + dt_s * k3, k4, a4)) return;
  const J d4 = a4 * (eye + dt_s * d3);
  out.z = z0 + (dt_s / S(6)) * (k1 + S(2) * k2 + S(2) * k3 + k4);
  out.Phi = eye + (dt_s / S(6)) * (d1 + S(2) * d2 + S(2) * d3 + d4);
  out.ok = true;
}

// Discrete process noise of white joint torque w (PSD Qc = psd I, (N m)^2 s) over dt, with
// B = M^{-1} held over the step (L0 its Cholesky factor of M):
//   Q = [dt^3/3 W, dt^2/2 W; dt^2/2 W, dt W],  W = B Qc B^T.
template <int N, typename S>
inline Mat<S, 2 * N, 2 * N> discreteProcessNoise(const Mat<S, N, N>& l0, S torque_psd, S dt_s) {
  Mat<S, N, N> minv = Mat<S, N, N>::Identity();
  choleskySolveInPlace<S, N, N>(l0, minv);
  const Mat<S, N, N> w = torque_psd * (minv * minv.transpose());
  const S dt2 = dt_s * dt_s;
  Mat<S, 2 * N, 2 * N> q;
  q.template block<N, N>(0, 0) = (dt2 * dt_s / S(3)) * w;
  q.template block<N, N>(0, N) = (dt2 / S(2)) * w;
  q.template block<N, N>(N, 0) = (dt2 / S(2)) * w;
  q.template block<N, N>(N, N) = dt_s * w;
  return q;
}

}  // namespace linkfuse::est
