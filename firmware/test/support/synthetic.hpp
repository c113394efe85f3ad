// Synthetic truth and sensor data for the filter tests, generated from the process model and the
// sensor models with known noise (as the consistency tests require), plus an independent
// forward-kinematics reference for accelerations (positions differentiated numerically).
// Conventions: world z up, links in the xy plane, readings in each sensor's own axes.
#pragma once

#include <array>
#include <cmath>
#include <random>

#include <linkfuse_estimator.hpp>

namespace linkfuse::test {

using namespace linkfuse::est;

constexpr double kGravity = 9.80665;

// World position of a point at pos (link frame) on link k, for absolute angles theta.
template <int N>
Eigen::Vector2d pointWorld(const Params<N, double>& p, const Eigen::Matrix<double, N, 1>& theta,
                           int k, const Eigen::Vector2d& pos) {
  Eigen::Vector2d r = Eigen::Vector2d::Zero();
  for (int j = 0; j < k; ++j)
    r += p.links[j].length_m * Eigen::Vector2d(std::cos(theta(j)), std::sin(theta(j)));
  return r + rot2<double>(theta(k)) * pos;
}

// World acceleration of that point from the forward kinematics alone:
//   a = sum_j dp/dtheta_j alpha_j + sum_jk d2p/dtheta_j dtheta_k omega_j omega_k,
// both derivatives by central differences (independent of the filter's analytic model).
template <int N>
Eigen::Vector2d pointAccelWorld(const Params<N, double>& p, const Eigen::Matrix<double, N, 1>& th,
                                const Eigen::Matrix<double, N, 1>& om,
                                const Eigen::Matrix<double, N, 1>& al, int k,
                                const Eigen::Vector2d& pos) {
  const double h = 1e-4;
  Eigen::Vector2d a = Eigen::Vector2d::Zero();
  for (int j = 0; j < N; ++j) {
    Eigen::Matrix<double, N, 1> tp = th, tm = th;
    tp(j) += h;
    tm(j) -= h;
    a += (pointWorld<N>(p, tp, k, pos) - pointWorld<N>(p, tm, k, pos)) / (2 * h) * al(j);
    for (int l = 0; l < N; ++l) {
      auto at = [&](double dj, double dl) {
        Eigen::Matrix<double, N, 1> t = th;
        t(j) += dj;
        t(l) += dl;
        return pointWorld<N>(p, t, k, pos);
      };
      const Eigen::Vector2d d2 = (at(h, h) - at(h, -h) - at(-h, h) + at(-h, -h)) / (4 * h * h);
      a += d2 * om(j) * om(l);
    }
  }
  return a;
}

template <int N>
struct Truth {
  Eigen::Matrix<double, 2 * N, 1> z;  // [q; qd]
  Eigen::Matrix<double, N, 1> bias;   // gyro biases, rad/s
  Eigen::Matrix<double, N, 1> scale = Eigen::Matrix<double, N, 1>::Zero();  // gyro scale errors
  Eigen::Matrix<double, N, 1> accel_offset = Eigen::Matrix<double, N, 1>::Zero();  // along the link, m/s^2
};

// Draws a standard normal vector and colours it with the Cholesky factor of cov.
template <int M>
Eigen::Matrix<double, M, 1> drawGaussian(std::mt19937& rng, const Eigen::Matrix<double, M, M>& cov) {
  std::normal_distribution<double> n01(0.0, 1.0);
  Eigen::Matrix<double, M, M> l = cov;
  Eigen::Matrix<double, M, 1> e;
  for (int i = 0; i < M; ++i) e(i) = n01(rng);
  if (!choleskyInPlace<double, M>(l)) return Eigen::Matrix<double, M, 1>::Zero();
  return l.template triangularView<Eigen::Lower>() * e;
}

// One step of the process model itself: RK4 of the free dynamics plus noise drawn from the same
// discrete Q the filter uses, and the bias random walk.
template <int N>
bool truthStep(const Params<N, double>& p, const ChainCoefficients<N, double>& cf, Truth<N>& t,
               double dt, std::mt19937& rng) {
  Rk4Result<N, double> r;
  rk4Step<N, double>(cf, t.z, dt, r);
  if (!r.ok) return false;
  const auto q = discreteProcessNoise<N, double>(r.L0, p.torque_psd_N2m2s, dt);
  t.z = r.z + drawGaussian<2 * N>(rng, q);
  std::normal_distribution<double> n01(0.0, 1.0);
  for (int i = 0; i < N; ++i) t.bias(i) += p.gyro_bias_rw_rad_s_sqrt_s * std::sqrt(dt) * n01(rng);
  return true;
}

struct SensorTruthOptions {
  bool noise = true;
  Eigen::Vector2d field_world_uT{20.0, 5.0};
  double field_up_uT = -40.0;
  Eigen::Vector2d common_offset_uT{0.0, 0.0};        // same in A's and B's own frames
  Eigen::Vector2d differential_offset_uT{0.0, 0.0};  // added to A only
  bool mags = true;
};

// Raw readings of every sensor for the true state, in sensor axes, with the configured noise.
template <int N>
Sample<N, double> makeSample(const Params<N, double>& p, const ChainCoefficients<N, double>& cf,
                             const Truth<N>& t, std::mt19937& rng, const SensorTruthOptions& o = {}) {
  std::normal_distribution<double> n01(0.0, 1.0);
  auto nz = [&](double s) { return o.noise ? s * n01(rng) : 0.0; };
  const Eigen::Matrix<double, N, 1> q = t.z.template head<N>(), qd = t.z.template tail<N>();
  const Eigen::Matrix<double, N, 1> th = cumulative<N, double>(q), om = cumulative<N, double>(qd);
  DynamicsEval<N, double> ev;
  evalDynamics<N, double>(cf, q, qd, false, ev);
  const Eigen::Matrix<double, N, 1> al = cumulative<N, double>(ev.qdd);
  Sample<N, double> s;
  for (int i = 0; i < N; ++i) {
    const Eigen::Vector2d a_w = pointAccelWorld<N>(p, th, om, al, i, p.imu[i].pos_link_m);
    const Eigen::Vector2d a_l = rot2<double>(th(i)).transpose() * a_w;
    Eigen::Vector3d a3(a_l.x() + t.accel_offset(i) + nz(p.accel_noise_m_s2), a_l.y() + nz(p.accel_noise_m_s2),
                       kGravity + nz(p.accel_noise_m_s2));
    s.accel_m_s2[i] = p.imu[i].R_link_sensor.transpose() * a3;
    Eigen::Vector3d g3(nz(p.gyro_noise_rad_s), nz(p.gyro_noise_rad_s),
                       (1.0 + t.scale(i)) * om(i) + t.bias(i) + nz(p.gyro_noise_rad_s));
    s.gyro_rad_s[i] = p.imu[i].R_link_sensor.transpose() * g3;
    s.flags[i] = kSampleGyro | kSampleAccel;
    if (o.mags) {
      const Eigen::Vector2d m_l = rot2<double>(th(i)).transpose() * o.field_world_uT;
      const Eigen::Vector3d m3(m_l.x(), m_l.y(), o.field_up_uT);
      Eigen::Vector3d za = p.mag_a[i].R_link_sensor.transpose() * m3;
      Eigen::Vector3d zb = p.mag_b[i].R_link_sensor.transpose() * m3;
      for (int ax = 0; ax < 2; ++ax) {
        za(ax) += o.common_offset_uT(ax) + o.differential_offset_uT(ax) + nz(p.mag_noise_uT);
        zb(ax) += o.common_offset_uT(ax) + nz(p.mag_b_noise_uT);
      }
      za(2) += nz(p.mag_noise_uT);
      zb(2) += nz(p.mag_b_noise_uT);
      s.mag_a_uT[i] = za;
      s.mag_b_uT[i] = zb;
      s.flags[i] |= kSampleMagA | kSampleMagB;
    }
  }
  return s;
}

// Wilson-Hilferty approximation of the chi-square quantile for k degrees of freedom.
inline double chi2Quantile(double k, double z_score) {
  const double a = 2.0 / (9.0 * k);
  const double c = 1.0 - a + z_score * std::sqrt(a);
  return k * c * c * c;
}

}  // namespace linkfuse::test
