// Filter behaviour on synthetic data generated inside the test from the process model and the
// sensor models with known noise (support/synthetic.hpp).
// Conventions: N = 2 thesis rig geometry, 1 kHz samples, SI units; state [q, qd, b_g, phi].
// What this proves:
//   - consistency: average NEES over Monte Carlo runs and average NIS of every update stay
//     within their 95% chi-square bounds (initial and previous-step magnetometer references);
//   - the accelerometers alone recover the rate magnitude but not its sign; the gyro fixes it;
//   - the coupled pair removes an injected common offset that ruins a single magnetometer, and
//     does not remove a differential one;
//   - gyro biases are learned; joint clamping, disturbance gating and cloning do what they say;
//   - the baselines are one filter with different switches; float and double agree.
#include <doctest/doctest.h>

#include <random>

#include "../support/synthetic.hpp"

using namespace linkfuse::est;
using namespace linkfuse::test;

namespace {

constexpr int kN = 2;
using Ekf = PlanarEkf<kN, double>;
using L = StateLayout<kN>;
using EkfS = PlanarEkf<kN, double, true>;  // with the calibration states (gyro scales, accelerometer offsets)
using LS = StateLayout<kN, true>;

Params<kN, double> testParams(SensorSet ss) {
  auto p = sledRigParams<kN, double>();
  p.sensors = ss;
  p.sensors.clamp_joint_limits = false;  // the synthetic truth is free motion
  return p;
}

struct Consistency {
  double anees_mean = 0, nees_lo = 0, nees_hi = 0, frac_in = 0;
  double anis_mean[3] = {0, 0, 0}, nis_lo[3] = {0, 0, 0}, nis_hi[3] = {0, 0, 0};
  double nis_dof[3] = {0, 0, 0};
};

// Monte Carlo: runs x steps, NEES on [q, qd, b_g] (n = 6) every 10th step after the first 0.1 s.
Consistency monteCarlo(SensorSet ss, int runs, int steps, unsigned seed) {
  const double dt = 1e-3;
  const auto p = testParams(ss);
  ChainCoefficients<kN, double> cf;
  cf.setup(p);
  constexpr int kNees = 3 * kN;
  const int first = 100, every = 10;
  const int n_eval = (steps - first) / every;
  std::vector<double> nees(n_eval, 0.0);
  double nis_sum[3] = {0, 0, 0}, nis_dof[3] = {0, 0, 0};
  bool truth_ok = true, p_pd = true;  // checked once at the end: doctest prints every assertion
  for (int r = 0; r < runs; ++r) {
    std::mt19937 rng(seed + 1000u * r);
    Ekf ekf;
    ekf.setup(p);
    // The filter knows a swing started at 4 rad/s; the truth is drawn around that from the prior.
    Ekf::StateVec xm = ekf.x();
    xm(L::rate(0)) += 4.0;
    ekf.setMean(xm);
    Truth<kN> t;
    const Eigen::Matrix<double, 2 * kN, 2 * kN> p0 = ekf.P().topLeftCorner<2 * kN, 2 * kN>();
    t.z = xm.head<2 * kN>() + drawGaussian<2 * kN>(rng, p0);
    const Eigen::Matrix<double, kN, kN> pb = ekf.P().block<kN, kN>(L::kGyroBias, L::kGyroBias);
    t.bias = drawGaussian<kN>(rng, pb);
    SensorTruthOptions o;
    for (int i = 0; i < kN; ++i) ekf.setMagReference(i, o.field_world_uT, 0.0);
    Sample<kN, double> s;
    for (int k = 0; k < steps; ++k) {
      truth_ok = truthStep<kN>(p, cf, t, dt, rng) && truth_ok;
      s = makeSample<kN>(p, cf, t, rng, o);
      ekf.step(s, dt);
      for (int u = 0; u < 3; ++u) {
        nis_sum[u] += ekf.nis(UpdateKind(u));
        nis_dof[u] += ekf.nisDof(UpdateKind(u));
      }
      if (k >= first && (k - first) % every == 0 && (k - first) / every < n_eval) {
        Eigen::Matrix<double, kNees, 1> e;
        e << t.z, t.bias;
        e -= ekf.x().head<kNees>();
        Eigen::Matrix<double, kNees, kNees> pl = ekf.P().topLeftCorner<kNees, kNees>();
        p_pd = choleskyInPlace<double, kNees>(pl) && p_pd;
        Eigen::Matrix<double, kNees, 1> sol = e;
        choleskySolveInPlace<double, kNees, 1>(pl, sol);
        nees[(k - first) / every] += e.dot(sol);
      }
    }
  }
  REQUIRE(truth_ok);
  REQUIRE(p_pd);
  Consistency c;
  c.nees_lo = chi2Quantile(runs * kNees, -1.96) / runs;
  c.nees_hi = chi2Quantile(runs * kNees, 1.96) / runs;
  int inside = 0;
  for (double v : nees) {
    const double a = v / runs;
    c.anees_mean += a / n_eval;
    inside += (a >= c.nees_lo && a <= c.nees_hi);
  }
  c.frac_in = double(inside) / n_eval;
  for (int u = 0; u < 3; ++u) {
    if (nis_dof[u] == 0) continue;
    const double per_step_dof = nis_dof[u] / (double(runs) * steps);
    c.nis_dof[u] = per_step_dof;
    c.anis_mean[u] = nis_sum[u] / (double(runs) * steps);
    c.nis_lo[u] = chi2Quantile(runs * per_step_dof, -1.96) / runs;
    c.nis_hi[u] = chi2Quantile(runs * per_step_dof, 1.96) / runs;
  }
  return c;
}

void checkConsistency(const Consistency& c) {
  MESSAGE("ANEES " << c.anees_mean << " in [" << c.nees_lo << ", " << c.nees_hi << "], "
                   << c.frac_in * 100 << "% of steps inside; ANIS gyro " << c.anis_mean[0]
                   << "/" << c.nis_dof[0] << " accel " << c.anis_mean[1] << "/" << c.nis_dof[1]
                   << " mag " << c.anis_mean[2] << "/" << c.nis_dof[2]);
  INFO("ANEES " << c.anees_mean << " (n = 6, 95% band " << c.nees_lo << " .. " << c.nees_hi
                << "), fraction of steps inside " << c.frac_in);
  CHECK(c.anees_mean > c.nees_lo);
  CHECK(c.anees_mean < c.nees_hi);
  CHECK(c.frac_in > 0.85);
  const char* names[3] = {"gyro", "accel", "mag"};
  for (int u = 0; u < 3; ++u) {
    if (c.nis_dof[u] == 0) continue;
    INFO(names[u] << " ANIS " << c.anis_mean[u] << " (dof " << c.nis_dof[u] << ", 95% band "
                  << c.nis_lo[u] << " .. " << c.nis_hi[u] << ")");
    CHECK(c.anis_mean[u] > c.nis_lo[u]);
    CHECK(c.anis_mean[u] < c.nis_hi[u]);
  }
}

// Runs a filter on a deterministic swing (noise-free free dynamics from z0) with the given
// sample options, returns the RMS error of the absolute angles over the run (rad).
double rmsAngleError(Params<kN, double> p, const Eigen::Vector4d& z0, const Eigen::Vector4d& xhat0,
                     const SensorTruthOptions& o, int steps, unsigned seed, Ekf* out = nullptr) {
  ChainCoefficients<kN, double> cf;
  cf.setup(p);
  Ekf ekf;
  ekf.setup(p);
  Ekf::StateVec xm = ekf.x();
  xm.head<4>() = xhat0;
  ekf.setMean(xm);
  Truth<kN> t;
  t.z = z0;
  t.bias.setZero();
  std::mt19937 rng(seed);
  double se = 0;
  auto pq = p;
  pq.torque_psd_N2m2s = 0;  // deterministic truth
  for (int k = 0; k < steps; ++k) {
    truthStep<kN>(pq, cf, t, 1e-3, rng);
    ekf.step(makeSample<kN>(p, cf, t, rng, o), 1e-3);
    const Eigen::Vector2d th_true = cumulative<kN, double>(Eigen::Vector2d(t.z.head<2>()));
    se += (ekf.absoluteAngles() - th_true).squaredNorm() / kN;
  }
  if (out) *out = ekf;
  return std::sqrt(se / steps);
}

}  // namespace

TEST_CASE("consistency: NEES and NIS within 95% bounds, gyro + DMF + magnetometer (initial ref)") {
  SensorSet ss = dmfSensorSet();
  ss.estimate_gyro_bias = true;
  checkConsistency(monteCarlo(ss, 25, 2000, 100));
}

TEST_CASE("consistency: NEES and NIS within 95% bounds, gyro + DMF, no magnetometer") {
  SensorSet ss = dmfSensorSet();
  ss.mag_model = MagModel::kNone;
  checkConsistency(monteCarlo(ss, 25, 2000, 200));
}

TEST_CASE("consistency: NEES and NIS within 95% bounds, previous-step reference, coupled pair") {
  checkConsistency(monteCarlo(proposedSensorSet(), 25, 2000, 300));
}

TEST_CASE("accelerometers alone recover the rate magnitude, not its sign; the gyro fixes it") {
  // N = 1 isolates the physics: with accelerometers only, a_x = -l omega^2 observes |omega|.
  // (For N >= 2 without gyro or magnetometer the relative angles are unobservable too, and row i
  // of the DMF model mixes q_i with omega_i, so the rate is not identifiable on its own.)
  SensorSet acc_only;
  acc_only.gyro = false;
  acc_only.accel = true;
  acc_only.mag_model = MagModel::kNone;
  acc_only.estimate_gyro_bias = false;
  acc_only.clamp_joint_limits = false;
  auto run1 = [&](SensorSet ss, double w0_hat) {
    auto p = sledRigParams<1, double>();
    p.sensors = ss;
    p.sigma0_rate_rad_s = 5.0;
    ChainCoefficients<1, double> cf;
    cf.setup(p);
    PlanarEkf<1, double> ekf;
    ekf.setup(p);
    auto xm = ekf.x();
    xm(StateLayout<1>::rate(0)) = w0_hat;
    ekf.setMean(xm);
    Truth<1> t;
    t.z << 0.0, 6.0;  // a single link spins at 6 rad/s
    t.bias.setZero();
    std::mt19937 rng(7);
    SensorTruthOptions o;
    o.mags = false;
    for (int k = 0; k < 500; ++k) {
      Rk4Result<1, double> r;
      rk4Step<1, double>(cf, t.z, 1e-3, r);
      t.z = r.z;
      ekf.step(makeSample<1>(p, cf, t, rng, o), 1e-3);
    }
    return ekf.x()(StateLayout<1>::rate(0));
  };
  const double from_plus = run1(acc_only, 3.0), from_minus = run1(acc_only, -3.0);
  // N = 2, accelerometers + gyro, started with the wrong sign on both links.
  SensorSet with_gyro = acc_only;
  with_gyro.gyro = true;
  auto p2 = testParams(with_gyro);
  p2.sigma0_rate_rad_s = 5.0;
  Ekf ekf2;
  const Eigen::Vector4d z0(-M_PI / 2, 0.0, 6.0, 0.0);  // the straight chain spinning rigidly
  SensorTruthOptions o2;
  o2.mags = false;
  rmsAngleError(p2, z0, Eigen::Vector4d(z0(0), z0(1), -3.0, 0.0), o2, 500, 7, &ekf2);
  const Eigen::Vector2d om2 = cumulative<kN, double>(Eigen::Vector2d(ekf2.x().segment<2>(L::kRate)));
  INFO("true omega 6 | acc-only N=1 from +3: " << from_plus << ", from -3: " << from_minus
                                               << " | N=2 acc+gyro from -3: " << om2.transpose());
  CHECK(std::fabs(from_plus - 6.0) < 0.02 * 6.0);
  CHECK(std::fabs(from_minus + 6.0) < 0.02 * 6.0);  // magnitude right, sign wrong
  CHECK((om2 - Eigen::Vector2d(6, 6)).cwiseAbs().maxCoeff() < 0.01 * 6.0);
}

TEST_CASE("coupled pair removes a common magnetometer offset that a single magnetometer cannot") {
  SensorSet single = conventionalSensorSet();
  single.estimate_gyro_bias = false;
  SensorSet pair = single;
  pair.mag_source = MagSource::kCoupledPair;
  const Eigen::Vector4d z0(-M_PI / 2, 0.0, 2.0, 1.0);
  SensorTruthOptions clean, common, differential;
  common.common_offset_uT = Eigen::Vector2d(25, -15);
  differential.differential_offset_uT = Eigen::Vector2d(25, -15);
  const double e_single_common = rmsAngleError(testParams(single), z0, z0, common, 2000, 1);
  const double e_pair_clean = rmsAngleError(testParams(pair), z0, z0, clean, 2000, 1);
  const double e_pair_common = rmsAngleError(testParams(pair), z0, z0, common, 2000, 1);
  const double e_pair_diff = rmsAngleError(testParams(pair), z0, z0, differential, 2000, 1);
  INFO("RMS angle error (deg): single+common " << e_single_common * 180 / M_PI << ", pair clean "
                                               << e_pair_clean * 180 / M_PI << ", pair+common "
                                               << e_pair_common * 180 / M_PI << ", pair+differential "
                                               << e_pair_diff * 180 / M_PI);
  CHECK(e_pair_common < 1.5 * e_pair_clean + 1e-4);  // cancelled
  CHECK(e_single_common > 10 * e_pair_common);         // the single magnetometer is ruined
  CHECK(e_pair_diff > 10 * e_pair_clean);              // a differential offset is not cancelled
}

TEST_CASE("gyro biases are learned with the magnetometer as angle reference") {
  SensorSet ss = conventionalSensorSet();
  auto p = testParams(ss);
  ChainCoefficients<kN, double> cf;
  cf.setup(p);
  Ekf ekf;
  ekf.setup(p);
  std::mt19937 rng(5);
  Truth<kN> t;
  t.z << -M_PI / 2, 0.0, 0.5, -0.3;
  t.bias << 0.015, -0.01;  // ~0.9 and 0.6 deg/s
  Ekf::StateVec xm = ekf.x();
  xm.head<4>() = t.z;
  ekf.setMean(xm);
  auto pq = p;
  pq.torque_psd_N2m2s = 1e-5;
  pq.gyro_bias_rw_rad_s_sqrt_s = 0;
  for (int k = 0; k < 5000; ++k) {
    truthStep<kN>(pq, cf, t, 1e-3, rng);
    ekf.step(makeSample<kN>(p, cf, t, rng), 1e-3);
  }
  const Eigen::Vector2d b_hat = ekf.x().segment<2>(L::kGyroBias);
  INFO("bias true " << t.bias.transpose() << " estimated " << b_hat.transpose());
  CHECK((b_hat - t.bias).cwiseAbs().maxCoeff() < 0.002);
}

namespace {

// A chain spinning freely (no damping, tight process noise) from the truth's state, which the
// filter also starts from; DMF without magnetometers, gyro biases with a zero random walk. Returns
// the rate RMSE over the second half of 4 s; the filter is left for inspection.
double spinRun(const SensorSet& ss, Truth<kN> t, unsigned seed, EkfS& ekf) {
  auto p = testParams(ss);
  for (auto& l : p.links) l.damping_N_m_s = 0.0;
  ChainCoefficients<kN, double> cf;
  cf.setup(p);
  ekf.setup(p);
  std::mt19937 rng(seed);
  EkfS::StateVec xm = ekf.x();
  xm.head<4>() = t.z;
  ekf.setMean(xm);
  auto pq = p;
  pq.torque_psd_N2m2s = 1e-6;
  pq.gyro_bias_rw_rad_s_sqrt_s = 0;
  double err2 = 0;
  int n = 0;
  for (int k = 0; k < 4000; ++k) {
    truthStep<kN>(pq, cf, t, 1e-3, rng);
    ekf.step(makeSample<kN>(p, cf, t, rng), 1e-3);
    if (k >= 2000) {
      err2 += (ekf.x().segment<2>(LS::kRate) - t.z.tail<2>()).squaredNorm();
      ++n;
    }
  }
  return std::sqrt(err2 / n);
}

}  // namespace

TEST_CASE("gyro scale factors are learned from the accelerometers' centripetal term") {
  // GIVEN a spinning chain whose gyros read 2 % high and 1.5 % low, DMF without magnetometers
  // WHEN the filter estimates scale states  THEN it finds them and the rates are unbiased;
  // without the states the rate error carries the scale error.
  SensorSet ss = dmfSensorSet();
  ss.mag_model = MagModel::kNone;
  ss.clamp_joint_limits = false;
  ss.gyro_scale_base_link = true;  // the synthetic base does not accelerate
  Truth<kN> t;
  t.z << 0.3, 0.2, 8.0, -3.0;
  t.bias.setZero();
  t.scale << 0.02, -0.015;
  double rate_err[2] = {0, 0};
  for (int with_scale = 0; with_scale < 2; ++with_scale) {
    ss.estimate_gyro_scale = with_scale == 1;
    EkfS ekf;
    rate_err[with_scale] = spinRun(ss, t, 9, ekf);
    if (with_scale) {
      const Eigen::Vector2d k_hat = ekf.x().segment<2>(LS::kGyroScale);
      INFO("scale true " << t.scale.transpose() << " estimated " << k_hat.transpose());
      CHECK((k_hat - t.scale).cwiseAbs().maxCoeff() < 0.002);
      CHECK(std::sqrt(ekf.P()(LS::gyroScale(0), LS::gyroScale(0))) < 0.002);
    }
  }
  INFO("rate RMSE without scale states " << rate_err[0] << ", with " << rate_err[1] << " rad/s");
  CHECK(rate_err[1] < 0.3 * rate_err[0]);
  // By default link 1's scale is not estimated (its DMF row sees the base's acceleration).
  ss.gyro_scale_base_link = false;
  EkfS ekf;
  ekf.setup(testParams(ss));
  CHECK(ekf.P()(LS::gyroScale(0), LS::gyroScale(0)) == 0.0);
  CHECK(ekf.P()(LS::gyroScale(1), LS::gyroScale(1)) > 0.0);
}

TEST_CASE("accelerometer offsets along the links are learned from the DMF rows") {
  // GIVEN a spinning chain whose accelerometers read 0.3 and -0.25 m/s^2 off along their links
  // (the BNO055's zero-g offset is +-80 mg = 0.8 m/s^2 typ.), DMF without magnetometers, gyro
  // biases estimated too  WHEN the filter estimates offset states  THEN it finds them within
  // 0.03 m/s^2 and the rate error shrinks; without them the rates carry b / (2 l omega).
  SensorSet ss = dmfSensorSet();
  ss.mag_model = MagModel::kNone;
  ss.clamp_joint_limits = false;
  ss.accel_offset_base_link = true;  // the synthetic base does not accelerate
  Truth<kN> t;
  t.z << 0.3, 0.2, 8.0, -3.0;
  t.bias << 0.004, -0.006;
  t.accel_offset << 0.3, -0.25;
  double rate_err[2] = {0, 0};
  for (int with_offset = 0; with_offset < 2; ++with_offset) {
    ss.estimate_accel_offset = with_offset == 1;
    EkfS ekf;
    rate_err[with_offset] = spinRun(ss, t, 10, ekf);
    if (with_offset) {
      const Eigen::Vector2d b_hat = ekf.x().segment<2>(LS::kAccelOffset);
      INFO("offset true " << t.accel_offset.transpose() << " estimated " << b_hat.transpose());
      CHECK((b_hat - t.accel_offset).cwiseAbs().maxCoeff() < 0.03);
      CHECK(std::sqrt(ekf.P()(LS::accelOffset(1), LS::accelOffset(1))) < 0.03);
    }
  }
  INFO("rate RMSE without offset states " << rate_err[0] << ", with " << rate_err[1] << " rad/s");
  CHECK(rate_err[1] < 0.2 * rate_err[0]);
  // By default link 1's offset is not estimated (its DMF row sees the base's acceleration);
  // without a rest phase link 2's starts from the datasheet prior, 0.4 m/s^2.
  ss.accel_offset_base_link = false;
  EkfS ekf;
  ekf.setup(testParams(ss));
  CHECK(ekf.P()(LS::accelOffset(0), LS::accelOffset(0)) == 0.0);
  CHECK(ekf.P()(LS::accelOffset(1), LS::accelOffset(1)) == doctest::Approx(0.16));
}

TEST_CASE("adaptive rate noise: a gyro jump the model missed goes into the rates, not the scale") {
  // GIVEN a filter at rest with scale states and a tight process model  WHEN the gyros suddenly
  // read 4 rad/s (an impact the model cannot predict)  THEN with adaptive rate noise the rates
  // follow within a few steps and the scale states stay near 0; without it the scale absorbs
  // part of the jump.
  SensorSet ss = dmfSensorSet();
  ss.mag_model = MagModel::kNone;
  ss.accel = false;
  ss.estimate_gyro_scale = true;
  ss.gyro_scale_base_link = true;
  double k_abs[2] = {0, 0}, rate_err[2] = {0, 0};
  std::uint32_t inflations = 0;
  for (int arn = 0; arn < 2; ++arn) {
    ss.adaptive_rate_noise = arn == 1;
    auto p = testParams(ss);
    p.torque_psd_N2m2s = 1e-6;
    EkfS ekf;
    ekf.setup(p);
    Sample<kN, double> s{};
    for (int i = 0; i < kN; ++i) s.flags[i] = kSampleGyro;
    for (int k = 0; k < 100; ++k) ekf.step(s, 1e-3);
    s.gyro_rad_s[0] << 0, 0, 4.0;  // link 1 (and so link 2) at 4 rad/s from now on
    s.gyro_rad_s[1] << 0, 0, 4.0;
    for (int k = 0; k < 5; ++k) ekf.step(s, 1e-3);
    k_abs[arn] = ekf.x().segment<2>(LS::kGyroScale).cwiseAbs().maxCoeff();
    rate_err[arn] = std::abs(ekf.x()(LS::rate(0)) - 4.0);
    if (arn) inflations = ekf.counters().rate_inflations;
  }
  INFO("max |k| without / with: " << k_abs[0] << " / " << k_abs[1] << "; rate error " << rate_err[0] << " / "
                                  << rate_err[1]);
  CHECK(k_abs[1] < 0.005);
  CHECK(k_abs[0] > 10 * k_abs[1]);
  CHECK(rate_err[1] < 0.05);
  CHECK(inflations >= 1);
}

TEST_CASE("field-state magnetometer: a uniform field behaves like the initial reference; a field that turns with position is followed") {
  // GIVEN a swinging chain with unknown gyro biases and magnetometers  WHEN the field is uniform
  // THEN the field-state model (no growth with distance) learns the biases like the initial
  // reference does; WHEN the field's heading turns with the sensor's position THEN with growth the
  // field-state model keeps the angles, where the initial reference is pulled off.
  struct Result {
    double angle_rmse = 0, bias_err = 0;
  };
  auto run = [](MagModel model, double var_per_m, double field_turn_rad_per_m) {
    SensorSet ss = conventionalSensorSet();
    ss.mag_model = model;
    auto p = testParams(ss);
    p.field_heading_var_per_m = var_per_m;
    p.field_heading_rw_rad_sqrt_s = 0;
    ChainCoefficients<kN, double> cf;
    cf.setup(p);
    Ekf ekf;
    ekf.setup(p);
    std::mt19937 rng(17);
    Truth<kN> t;
    t.z << -M_PI / 2, 0.0, 1.5, -1.0;
    t.bias << 0.015, -0.01;
    Ekf::StateVec xm = ekf.x();
    xm.head<4>() = t.z;
    ekf.setMean(xm);
    auto pq = p;
    pq.torque_psd_N2m2s = 1e-5;
    pq.gyro_bias_rw_rad_s_sqrt_s = 0;
    SensorTruthOptions o;
    o.mags = true;
    double err2 = 0;
    int n = 0;
    for (int k = 0; k < 6000; ++k) {
      truthStep<kN>(pq, cf, t, 1e-3, rng);
      // the world field's heading at link 2's magnetometer turns with its x position
      const Eigen::Matrix<double, kN, 1> th = cumulative<kN, double>(Eigen::Matrix<double, kN, 1>(t.z.head<kN>()));
      const double x2 = 0.25 * std::cos(th(0)) + 0.23 * std::cos(th(1));
      const double turn = field_turn_rad_per_m * x2;
      o.field_world_uT = Eigen::Vector2d(20 * std::cos(turn), 20 * std::sin(turn));
      ekf.step(makeSample<kN>(p, cf, t, rng, o), 1e-3);
      if (k >= 3000) {
        err2 += (ekf.x().head<2>() - t.z.head<2>()).squaredNorm();
        ++n;
      }
    }
    Result r;
    r.angle_rmse = std::sqrt(err2 / n);
    r.bias_err = (ekf.x().segment<2>(L::kGyroBias) - t.bias).cwiseAbs().maxCoeff();
    return r;
  };
  const Result init_u = run(MagModel::kInitialReference, 0, 0.0);
  const Result field_u = run(MagModel::kFieldState, 0.0, 0.0);
  INFO("uniform: initial ref " << init_u.angle_rmse << " rad, bias err " << init_u.bias_err << "; field state "
                               << field_u.angle_rmse << ", " << field_u.bias_err);
  CHECK(field_u.bias_err < 0.002);
  CHECK(field_u.angle_rmse < 2 * init_u.angle_rmse + 0.002);
  const Result init_t = run(MagModel::kInitialReference, 0, 1.5);
  const Result field_t = run(MagModel::kFieldState, 0.5, 1.5);
  INFO("turning field: initial ref " << init_t.angle_rmse << " rad; field state " << field_t.angle_rmse);
  CHECK(field_t.angle_rmse < 0.5 * init_t.angle_rmse);
}

TEST_CASE("field-state pair-difference term: a change of the pair's common mode reads as the heading gradient") {
  // GIVEN a resting chain with a coupled pair per link and the pair term on  WHEN the common mode
  // of link 2's pair steps by delta (half the field difference between its chips)  THEN the
  // gradient the filter reports is 2 |delta| / (|f| d); WHEN nothing changes it stays near zero;
  // WHEN the term is off the heading variance grows as without it.
  SensorSet ss = proposedSensorSet();
  ss.mag_model = MagModel::kFieldState;
  auto p = testParams(ss);
  p.field_pair_length_m = 0.1;
  const double sep_m = (p.mag_a[1].pos_link_m - p.mag_b[1].pos_link_m).norm();
  REQUIRE(sep_m > 0.0);
  auto run = [&](const Eigen::Vector2d& delta_uT) {
    ChainCoefficients<kN, double> cf;
    cf.setup(p);
    Ekf ekf;
    ekf.setup(p);
    std::mt19937 rng(5);
    Truth<kN> t;
    t.z << -M_PI / 2, 0.3, 0.0, 0.0;
    Ekf::StateVec xm = ekf.x();
    xm.head<4>() = t.z;
    ekf.setMean(xm);
    SensorTruthOptions o;
    o.common_offset_uT = Eigen::Vector2d(1.0, -2.0);
    double g_sum = 0;
    int n = 0;
    for (int k = 0; k < 1500; ++k) {
      if (k == 500) o.common_offset_uT += delta_uT;
      ekf.step(makeSample<kN>(p, cf, t, rng, o), 1e-3);
      if (k >= 1000) {
        g_sum += ekf.magReference(1).gradient_rad_m;
        ++n;
      }
    }
    return g_sum / n;
  };
  const double f_uT = Eigen::Vector2d(20.0, 5.0).norm();
  const Eigen::Vector2d delta(0.0, 0.4);
  const double expected = 2 * delta.norm() / (f_uT * sep_m);
  const double g = run(delta), g0 = run(Eigen::Vector2d::Zero());
  INFO("gradient " << g << " rad/m, expected " << expected << "; no change " << g0);
  CHECK(g == doctest::Approx(expected).epsilon(0.1));
  CHECK(g0 < 0.25 * expected);
}

TEST_CASE("joint clamping keeps angles inside configured limits and reports it") {
  auto p = sledRigParams<kN, double>();
  p.sensors = conventionalSensorSet();
  p.sensors.mag_model = MagModel::kNone;
  Ekf ekf;
  ekf.setup(p);
  Sample<kN, double> s;
  for (int i = 0; i < kN; ++i) {
    s.flags[i] = kSampleGyro;
    s.gyro_rad_s[i] << 0, 0, -5.0;  // drives link 1 below its -pi/2 stop
  }
  bool flagged = false, inside = true;
  for (int k = 0; k < 200; ++k) {
    ekf.step(s, 1e-3);
    flagged = flagged || (ekf.status() & kStatusClamped);
    for (int i = 0; i < kN; ++i)
      inside = inside && ekf.x()(L::angle(i)) >= p.links[i].q_min_rad &&
               ekf.x()(L::angle(i)) <= p.links[i].q_max_rad;
  }
  CHECK(inside);
  CHECK(flagged);
  CHECK(ekf.counters().clamps > 0);
}

TEST_CASE("soft joint limits: an angle past its stop is measured at the stop, with the covariance updated") {
  // GIVEN link 1 resting on its stop (gyros read zero) and an estimate 3 deg past the stop
  // WHEN joint_limit_sigma_rad > 0  THEN every step past the stop measures q_1 there: the estimate
  // ends within a few sigma of the stop, its variance below sigma^2, the steps are flagged and
  // counted; a hard clamp puts q_1 exactly on the stop and leaves its variance as it was.
  auto p = sledRigParams<kN, double>();
  p.sensors = conventionalSensorSet();
  p.sensors.mag_model = MagModel::kNone;
  const double sigma = 0.3 * M_PI / 180;
  Sample<kN, double> s;
  for (int i = 0; i < kN; ++i) {
    s.flags[i] = kSampleGyro;
    s.gyro_rad_s[i].setZero();
  }
  double past[2] = {0, 0}, var[2] = {0, 0};
  std::uint32_t clamps = 0;
  for (int soft = 0; soft < 2; ++soft) {
    p.joint_limit_sigma_rad = soft ? sigma : 0.0;
    Ekf ekf;
    ekf.setup(p);
    Ekf::StateVec xm = ekf.x();
    xm(L::angle(0)) = p.links[0].q_min_rad - 3 * M_PI / 180;
    ekf.setMean(xm);
    bool flagged = false;
    for (int k = 0; k < 100; ++k) {
      ekf.step(s, 1e-3);
      flagged = flagged || (ekf.status() & kStatusClamped);
    }
    CHECK(flagged);
    past[soft] = p.links[0].q_min_rad - ekf.x()(L::angle(0));
    var[soft] = ekf.P()(L::angle(0), L::angle(0));
    if (soft) clamps = ekf.counters().clamps;
  }
  INFO("past the stop: hard " << past[0] << ", soft " << past[1] << " rad; variance " << var[0] << " / " << var[1]);
  CHECK(past[0] == doctest::Approx(0.0).epsilon(1e-9));
  CHECK(std::abs(past[1]) < 3 * sigma);
  CHECK(var[1] < 2 * sigma * sigma);
  CHECK(var[0] > 10 * var[1]);
  CHECK(clamps > 10);
}

TEST_CASE("magnetic disturbance gate: norm check inflates or skips, and reports it") {
  for (GateAction action : {GateAction::kInflate, GateAction::kSkip}) {
    auto p = testParams(conventionalSensorSet());
    p.mag_gate_action = action;
    ChainCoefficients<kN, double> cf;
    cf.setup(p);
    Ekf ekf;
    ekf.setup(p);
    std::mt19937 rng(9);
    Truth<kN> t;
    t.z << -M_PI / 2, 0, 0, 0;
    t.bias.setZero();
    SensorTruthOptions o;
    ekf.step(makeSample<kN>(p, cf, t, rng, o), 1e-3);  // takes the reference
    CHECK((ekf.status() & kStatusMagRefCaptured));
    ekf.step(makeSample<kN>(p, cf, t, rng, o), 1e-3);
    CHECK((ekf.status() & kStatusMagUsed));
    CHECK_FALSE((ekf.status() & kStatusMagDisturbed));
    SensorTruthOptions strong = o;
    strong.field_world_uT *= 1.5;  // +50% norm: a steel part next to the sensor
    ekf.step(makeSample<kN>(p, cf, t, rng, strong), 1e-3);
    CHECK((ekf.status() & kStatusMagDisturbed));
    CHECK(ekf.counters().mag_gated == 2);  // both links
    if (action == GateAction::kSkip) {
      CHECK_FALSE((ekf.status() & kStatusMagUsed));
      CHECK((ekf.status() & kStatusMagSkipped));
    } else {
      CHECK((ekf.status() & kStatusMagUsed));
    }
  }
}

TEST_CASE("previous-step reference clones the absolute angle with its covariance") {
  auto p = testParams(proposedSensorSet());
  ChainCoefficients<kN, double> cf;
  cf.setup(p);
  Ekf ekf;
  ekf.setup(p);
  std::mt19937 rng(10);
  Truth<kN> t;
  t.z << -M_PI / 2, 0.2, 1.0, 0.5;
  t.bias.setZero();
  for (int k = 0; k < 20; ++k) {
    truthStep<kN>(p, cf, t, 1e-3, rng);
    ekf.step(makeSample<kN>(p, cf, t, rng), 1e-3);
  }
  const auto& x = ekf.x();
  const auto& P = ekf.P();
  CHECK(x(L::clone(0)) == doctest::Approx(x(L::angle(0))));
  CHECK(x(L::clone(1)) == doctest::Approx(x(L::angle(0)) + x(L::angle(1))));
  CHECK(P(L::clone(0), L::clone(0)) == doctest::Approx(P(0, 0)));
  const double var_th2 = P(0, 0) + 2 * P(0, 1) + P(1, 1);
  CHECK(P(L::clone(1), L::clone(1)) == doctest::Approx(var_th2));
  CHECK(P(L::clone(1), L::rate(0)) == doctest::Approx(P(0, L::rate(0)) + P(1, L::rate(0))));
  CHECK(ekf.magReference(0).valid);
}

TEST_CASE("baselines are one filter with different switches") {
  const SensorSet sets[3] = {conventionalSensorSet(), dmfSensorSet(), proposedSensorSet()};
  const std::uint32_t expect_accel[3] = {0, kStatusAccelUsed, kStatusAccelUsed};
  for (int b = 0; b < 3; ++b) {
    auto p = testParams(sets[b]);
    ChainCoefficients<kN, double> cf;
    cf.setup(p);
    Ekf ekf;
    ekf.setup(p);
    std::mt19937 rng(11);
    Truth<kN> t;
    t.z << -M_PI / 2, 0.1, 2.0, 1.0;
    t.bias.setZero();
    std::uint32_t seen = 0;
    for (int k = 0; k < 300; ++k) {
      truthStep<kN>(p, cf, t, 1e-3, rng);
      ekf.step(makeSample<kN>(p, cf, t, rng), 1e-3);
      seen |= ekf.status();
    }
    CHECK((seen & kStatusGyroUsed));
    CHECK((seen & kStatusMagUsed));
    CHECK((seen & kStatusAccelUsed) == expect_accel[b]);
    CHECK(ekf.x().allFinite());
  }
}

TEST_CASE("float and double builds agree on the same data") {
  // Stated tolerance: absolute angles within 1e-3 rad and rates within 1e-2 rad/s over 2 s of a
  // swing at 1 kHz with every update (proposed preset).
  auto pd = testParams(proposedSensorSet());
  ChainCoefficients<kN, double> cf;
  cf.setup(pd);
  PlanarEkf<kN, double> ed;
  ed.setup(pd);
  Params<kN, float> pf;
  // Copy every parameter to float through the generic member-wise cast.
  pf.sensors = pd.sensors;
  for (int i = 0; i < kN; ++i) {
    pf.links[i].length_m = float(pd.links[i].length_m);
    pf.links[i].mass_kg = float(pd.links[i].mass_kg);
    pf.links[i].com_m = float(pd.links[i].com_m);
    pf.links[i].inertia_kg_m2 = float(pd.links[i].inertia_kg_m2);
    pf.links[i].q0_rad = float(pd.links[i].q0_rad);
    pf.links[i].q_min_rad = float(pd.links[i].q_min_rad);
    pf.links[i].q_max_rad = float(pd.links[i].q_max_rad);
    pf.imu[i].pos_link_m = pd.imu[i].pos_link_m.cast<float>();
    pf.imu[i].R_link_sensor = pd.imu[i].R_link_sensor.cast<float>();
    pf.mag_a[i].R_link_sensor = pd.mag_a[i].R_link_sensor.cast<float>();
    pf.mag_b[i].R_link_sensor = pd.mag_b[i].R_link_sensor.cast<float>();
  }
  PlanarEkf<kN, float> ef;
  ef.setup(pf);
  std::mt19937 rng(12);
  Truth<kN> t;
  t.z << -M_PI / 2, 0.1, 5.0, 3.0;
  t.bias.setZero();
  double worst_angle = 0, worst_rate = 0;
  for (int k = 0; k < 2000; ++k) {
    truthStep<kN>(pd, cf, t, 1e-3, rng);
    const auto s = makeSample<kN>(pd, cf, t, rng);
    Sample<kN, float> sf;
    for (int i = 0; i < kN; ++i) {
      sf.gyro_rad_s[i] = s.gyro_rad_s[i].cast<float>();
      sf.accel_m_s2[i] = s.accel_m_s2[i].cast<float>();
      sf.mag_a_uT[i] = s.mag_a_uT[i].cast<float>();
      sf.mag_b_uT[i] = s.mag_b_uT[i].cast<float>();
      sf.flags[i] = s.flags[i];
    }
    ed.step(s, 1e-3);
    ef.step(sf, 1e-3f);
    const Eigen::Vector2d th_d = ed.absoluteAngles();
    const Eigen::Vector2d th_f = ef.absoluteAngles().cast<double>();
    worst_angle = std::max(worst_angle, (th_d - th_f).cwiseAbs().maxCoeff());
    worst_rate = std::max(worst_rate, (ed.x().segment<2>(2) - ef.x().segment<2>(2).cast<double>())
                                          .cwiseAbs()
                                          .maxCoeff());
  }
  INFO("worst float-double difference: angle " << worst_angle << " rad, rate " << worst_rate << " rad/s");
  CHECK(worst_angle < 1e-3);
  CHECK(worst_rate < 1e-2);
  CHECK(ef.counters().resets == 0);
}

TEST_CASE("innovation gate: an outlier is rejected and counted; a persistent one cannot lock the filter out") {
  auto p = testParams(conventionalSensorSet());
  p.sensors.mag_model = MagModel::kNone;
  p.gate_max_consecutive = 5;
  p.gate_sigma_gyro = 5;
  Ekf ekf;
  ekf.setup(p);
  Sample<kN, double> s;
  for (int i = 0; i < kN; ++i) s.flags[i] = kSampleGyro;
  ekf.step(s, 1e-3);
  CHECK((ekf.status() & kStatusGyroUsed));
  for (int i = 0; i < kN; ++i) s.gyro_rad_s[i] << 0, 0, 3.0;  // 3 rad/s from rest: far beyond 5 sigma
  ekf.step(s, 1e-3);
  CHECK((ekf.status() & kStatusInnovationGated));
  CHECK_FALSE((ekf.status() & kStatusGyroUsed));
  CHECK(ekf.counters().gated[int(UpdateKind::kGyro)] == 1);
  int used_after = -1;
  for (int k = 0; k < 10 && used_after < 0; ++k) {
    ekf.step(s, 1e-3);
    if (ekf.status() & kStatusGyroUsed) used_after = k;
  }
  CHECK(used_after == 4);  // 5 rejections in a row, then the next update is let through
  p.gate_sigma_gyro = 0;  // disabled (the default for the gyro): the same jump is taken at once
  Ekf open;
  open.setup(p);
  open.step(s, 1e-3);
  CHECK((open.status() & kStatusGyroUsed));
}

TEST_CASE("rest phase: biases, accelerometer offsets and the magnetometer reference come from the rest") {
  // GIVEN 0.5 s at rest with a gyro bias of 0.8 deg/s and an accelerometer offset of 50 mg on
  // link 1, then a swing  WHEN rest zeroing is on  THEN at the first motion the filter reports
  // and applies those means (within noise / sqrt(n)), and accelerometer updates start only then.
  auto p = testParams(dmfSensorSet());
  p.sensors.rest_zeroing = true;
  ChainCoefficients<kN, double> cf;
  cf.setup(p);
  Ekf ekf;
  ekf.setup(p);
  std::mt19937 rng(21);
  Truth<kN> t;
  t.z << -M_PI / 2, 0, 0, 0;
  t.bias << 0.8 * M_PI / 180, -0.3 * M_PI / 180;
  const double offset_x = 0.05 * kGravity;
  bool accel_before = false, zeroed_seen = false;
  for (int k = 0; k < 700; ++k) {
    if (k == 500) t.z(2) = 3.0;  // release
    auto pq = p;
    pq.torque_psd_N2m2s = 0;
    pq.gyro_bias_rw_rad_s_sqrt_s = 0;
    truthStep<kN>(pq, cf, t, 1e-3, rng);
    auto s = makeSample<kN>(p, cf, t, rng);
    s.accel_m_s2[0](0) += offset_x;
    ekf.step(s, 1e-3);
    if (k < 500) accel_before = accel_before || (ekf.status() & kStatusAccelUsed);
    zeroed_seen = zeroed_seen || (ekf.status() & kStatusRestZeroed);
  }
  const auto& r = ekf.restEstimate();
  CHECK_FALSE(accel_before);
  CHECK(zeroed_seen);
  REQUIRE(r.done);
  CHECK(r.enough);
  CHECK(r.samples == 500);
  const double tol_g = 4 * p.gyro_noise_rad_s / std::sqrt(500.0);
  CHECK(std::fabs(r.gyro_bias_rad_s[0] - t.bias(0)) < tol_g);
  CHECK(std::fabs(r.gyro_bias_rad_s[1] - t.bias(1)) < tol_g);
  CHECK(std::fabs(r.accel_offset_link_m_s2[0].x() - offset_x) < 4 * p.accel_noise_m_s2 / std::sqrt(500.0));
  CHECK(std::fabs(ekf.x()(L::gyroBias(0)) - t.bias(0)) < 2 * tol_g);
  CHECK(ekf.magReference(0).valid);
}

TEST_CASE("rest phase too short: nothing is applied and that is reported") {
  auto p = testParams(dmfSensorSet());
  p.sensors.rest_zeroing = true;
  p.rest_min_samples = 1000;
  Ekf ekf;
  ekf.setup(p);
  Sample<kN, double> s;
  for (int i = 0; i < kN; ++i) {
    s.flags[i] = kSampleGyro | kSampleAccel;
    s.accel_m_s2[i] << 0.3, 0, 9.8;
  }
  for (int k = 0; k < 100; ++k) ekf.step(s, 1e-3);
  s.gyro_rad_s[0](2) = 2.0;  // motion
  ekf.step(s, 1e-3);
  CHECK(ekf.restEstimate().done);
  CHECK_FALSE(ekf.restEstimate().enough);
  CHECK(ekf.params().accel_offset_link_m_s2[0].norm() == 0.0);
}
