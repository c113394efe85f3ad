// Numerical guards and the no-heap guarantee.
// Conventions: N = 2 rig, 1 kHz; "finite" means every entry of x and P is finite. What this proves:
//   - NaN/inf inputs, saturated sensors and bad sample periods are skipped, flagged and counted,
//     and leave the filter finite;
//   - a non-positive innovation covariance is rejected without touching the state;
//   - a diverged covariance and an impossible mass matrix reset the filter to its prior;
//   - random garbage never produces a NaN out;
//   - no path of step() calls operator new (and Eigen's own malloc is compiled out by
//     EIGEN_NO_MALLOC with asserts on).
#include <doctest/doctest.h>

#include <limits>
#include <memory>
#include <random>

#include "../support/heap_counter.hpp"
#include "../support/synthetic.hpp"

#ifndef EIGEN_NO_MALLOC
#error "the native test env must define EIGEN_NO_MALLOC"
#endif
#ifdef NDEBUG
#error "asserts must be on for EIGEN_NO_MALLOC to fire"
#endif

using namespace linkfuse::est;
using namespace linkfuse::test;

namespace {
constexpr int kN = 2;
using Ekf = PlanarEkf<kN, double>;
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kInf = std::numeric_limits<double>::infinity();

Sample<kN, double> restSample() {
  const auto p = sledRigParams<kN, double>();
  ChainCoefficients<kN, double> cf;
  cf.setup(p);
  Truth<kN> t;
  t.z << -M_PI / 2, 0, 0, 0;
  t.bias.setZero();
  std::mt19937 rng(1);
  return makeSample<kN>(p, cf, t, rng);
}

bool finite(const Ekf& e) { return e.x().allFinite() && e.P().allFinite(); }
}  // namespace

TEST_CASE("NaN and inf sensor inputs are skipped, flagged, counted; the filter stays finite") {
  Ekf ekf;
  ekf.setup(sledRigParams<kN, double>());
  auto s = restSample();
  s.gyro_rad_s[0](2) = kNaN;
  s.accel_m_s2[1](0) = kInf;
  s.mag_b_uT[0](1) = -kInf;
  for (int k = 0; k < 10; ++k) ekf.step(s, 1e-3);
  CHECK((ekf.status() & kStatusInputNonFinite));
  CHECK(ekf.counters().nonfinite_inputs == 30);
  CHECK(finite(ekf));
}

TEST_CASE("saturated accelerometer and gyro samples are kept out of the update") {
  auto p = sledRigParams<kN, double>();
  Ekf ekf;
  ekf.setup(p);
  auto s = restSample();
  for (int i = 0; i < kN; ++i) {
    s.accel_m_s2[i](0) = p.accel_range_m_s2;  // at the limit: the stopper impact
    s.gyro_rad_s[i](2) = -p.gyro_range_rad_s;
  }
  ekf.step(s, 1e-3);
  CHECK((ekf.status() & kStatusSaturated));
  CHECK_FALSE((ekf.status() & kStatusAccelUsed));
  CHECK_FALSE((ekf.status() & kStatusGyroUsed));
  CHECK(ekf.counters().saturated == 4);
  CHECK(finite(ekf));
}

TEST_CASE("bad sample periods skip the prediction and are flagged") {
  Ekf ekf;
  ekf.setup(sledRigParams<kN, double>());
  const auto s = restSample();
  for (double dt : {kNaN, -1e-3, 0.0, 5.0, kInf}) {
    const auto x_before = ekf.x();
    ekf.predict(dt);
    CHECK((ekf.x() - x_before).norm() == 0.0);
    ekf.step(s, dt);
    CHECK((ekf.status() & kStatusBadDt));
  }
  CHECK(ekf.counters().bad_dt == 10);
  CHECK(finite(ekf));
}

TEST_CASE("a non-positive innovation covariance is rejected and leaves the state untouched") {
  Ekf ekf;
  ekf.setup(sledRigParams<kN, double>());
  Measurement<double, 1, Ekf::kDim> m;
  m.y << 1.0;
  m.H.setZero();
  m.H(0, 0) = 1;
  m.R << -1.0;  // S = P00 - 1 < 0
  const auto x0 = ekf.x();
  const auto p0 = ekf.P();
  CHECK_FALSE(ekf.fuse<1>(m, UpdateKind::kMag));
  CHECK((ekf.x() - x0).norm() == 0.0);
  CHECK((ekf.P() - p0).norm() == 0.0);
  m.R << kNaN;
  CHECK_FALSE(ekf.fuse<1>(m, UpdateKind::kMag));
  CHECK(ekf.counters().rejected_updates == 2);
}

TEST_CASE("a diverged covariance resets the filter to its documented prior") {
  auto p = sledRigParams<kN, double>();
  p.max_variance = 10.0;
  p.torque_psd_N2m2s = 1e3;  // rate variance explodes within a few steps
  p.sensors.gyro = false;
  p.sensors.accel = false;
  p.sensors.mag_model = MagModel::kNone;
  Ekf ekf;
  ekf.setup(p);
  Sample<kN, double> s;
  bool reset_seen = false, always_finite = true;
  for (int k = 0; k < 50; ++k) {
    ekf.step(s, 1e-3);
    reset_seen = reset_seen || (ekf.status() & kStatusReset);
    always_finite = always_finite && finite(ekf);
  }
  CHECK(always_finite);
  CHECK(reset_seen);
  CHECK(ekf.counters().resets > 0);
}

TEST_CASE("an impossible mass matrix fails the prediction without a NaN") {
  auto p = sledRigParams<kN, double>();
  p.links[1].mass_kg = -3.0;
  p.links[1].inertia_kg_m2 = -1.0;
  Ekf ekf;
  ekf.setup(p);
  const auto s = restSample();
  for (int k = 0; k < 5; ++k) ekf.step(s, 1e-3);
  CHECK((ekf.status() & kStatusPredictFailed));
  CHECK(finite(ekf));
}

TEST_CASE("random garbage inputs never produce a NaN out") {
  std::mt19937 rng(2);
  std::uniform_real_distribution<double> u(-1, 1);
  std::uniform_int_distribution<int> pick(0, 9);
  Ekf ekf;
  auto p = sledRigParams<kN, double>();
  p.sensors = proposedSensorSet();
  ekf.setup(p);
  auto wild = [&]() {
    switch (pick(rng)) {
      case 0: return kNaN;
      case 1: return kInf;
      case 2: return 1e30 * u(rng);
      case 3: return 1e-30 * u(rng);
      default: return 100 * u(rng);
    }
  };
  bool all_finite = true;
  for (int k = 0; k < 20000; ++k) {
    Sample<kN, double> s;
    for (int i = 0; i < kN; ++i) {
      for (int a = 0; a < 3; ++a) {
        s.gyro_rad_s[i](a) = wild();
        s.accel_m_s2[i](a) = wild();
        s.mag_a_uT[i](a) = wild();
        s.mag_b_uT[i](a) = wild();
      }
      s.flags[i] = std::uint8_t(pick(rng) + 6);
    }
    ekf.step(s, pick(rng) == 0 ? wild() : 1e-3);
    all_finite = all_finite && finite(ekf);
  }
  CHECK(all_finite);
}

TEST_CASE("no heap: every update path of step() runs without operator new") {
  // Exercises predict, gyro, DMF (ideal and off-joint mounts), single and coupled magnetometers
  // with initial and previous-step references, gating (inflate and skip), rejections and resets.
  std::size_t allocations = 0;
  for (int variant = 0; variant < 6; ++variant) {
    auto p = sledRigParams<kN, double>();
    p.sensors = variant < 2 ? conventionalSensorSet() : proposedSensorSet();
    if (variant == 1) p.sensors.mag_source = MagSource::kCoupledPair;
    if (variant == 3) p.mag_gate_action = GateAction::kSkip;
    if (variant == 4)
      for (int i = 0; i < kN; ++i) p.imu[i].pos_link_m << 0.2, 0.01;
    if (variant == 5) p.max_variance = 1e-3;
    auto ekf = std::make_unique<Ekf>();
    ekf->setup(p);
    auto s = restSample();
    auto disturbed = s;
    for (int i = 0; i < kN; ++i) {
      disturbed.mag_a_uT[i] *= 2;
      disturbed.mag_b_uT[i] *= 2;
    }
    auto nan = s;
    nan.gyro_rad_s[0](2) = kNaN;
    const std::size_t before = heapAllocations();
    for (int k = 0; k < 100; ++k) ekf->step(k % 10 == 3 ? disturbed : (k % 10 == 7 ? nan : s), 1e-3);
    ekf->step(s, kNaN);
    allocations += heapAllocations() - before;
  }
  {  // the calibration build with every option: field state, scale and offset states, adaptive
     // rate noise, rest phase, soft joint limits
    auto p = sledRigParams<kN, double>();
    p.sensors = proposedSensorSet();
    p.sensors.mag_model = MagModel::kFieldState;
    p.sensors.estimate_gyro_scale = p.sensors.estimate_accel_offset = p.sensors.adaptive_rate_noise = true;
    p.sensors.rest_zeroing = true;
    p.joint_limit_sigma_rad = 0.005;
    p.field_pair_length_m = 0.1;
    auto ekf = std::make_unique<PlanarEkf<kN, double, true>>();
    ekf->setup(p);
    auto s = restSample();
    auto moving = s;
    for (int i = 0; i < kN; ++i) moving.gyro_rad_s[i] << 0, 0, -3.0;  // leaves the rest, drives past a stop
    const std::size_t before = heapAllocations();
    for (int k = 0; k < 400; ++k) ekf->step(k < 250 ? s : moving, 1e-3);
    allocations += heapAllocations() - before;
    CHECK(ekf->restEstimate().done);
    CHECK(ekf->counters().clamps > 0);
  }
  PlanarEkf<6, float> big;
  big.setup(sledRigParams<6, float>());
  Sample<6, float> s6;
  const std::size_t before = heapAllocations();
  for (int k = 0; k < 10; ++k) big.step(s6, 1e-3f);
  allocations += heapAllocations() - before;
  CHECK(allocations == 0);
  // The counter itself works: a deliberate allocation is seen.
  const std::size_t b2 = heapAllocations();
  void* probe = ::operator new(16);  // a direct call: new-expressions may be elided
  ::operator delete(probe);
  CHECK(heapAllocations() == b2 + 1);
}

TEST_CASE("a saturated accelerometer is replaced by the high-g part on its mount, with its own noise") {
  // GIVEN a fast-spinning chain whose BNO055 accelerometers read beyond +-16 g  WHEN a high-g
  // reading is present  THEN the DMF update runs with it (counted, status bit), its R uses the
  // high-g noise; without it the accelerometer update is skipped (saturated, counted).
  auto p = sledRigParams<2, double>();
  p.sensors = dmfSensorSet();
  p.sensors.mag_model = MagModel::kNone;
  p.sensors.clamp_joint_limits = false;
  PlanarEkf<2, double> with, without;
  with.setup(p);
  auto p2 = p;
  p2.sensors.use_highg = false;
  without.setup(p2);
  PlanarEkf<2, double>::StateVec x0 = with.x();
  x0(2) = 30.0;  // rad/s: 0.25 m * 900 = 225 m/s^2 centripetal, beyond 16 g
  with.setMean(x0);
  without.setMean(x0);
  Sample<2, double> s{};
  for (int i = 0; i < 2; ++i) {
    s.gyro_rad_s[i] << 0, 0, 30.0;
    s.accel_m_s2[i] << -160.0, 0, 9.81;                     // clipped at the BNO055's range
    s.highg_m_s2[i] << -0.25 * (i + 1) * 900.0, 0.0, 9.81;  // what the high-g part sees
    s.flags[i] = kSampleGyro | kSampleAccel | kSampleHighg;
  }
  with.step(s, 1e-3);
  without.step(s, 1e-3);
  CHECK((with.status() & kStatusHighgUsed) != 0);
  CHECK((with.status() & kStatusAccelUsed) != 0);
  CHECK(with.counters().highg_used == 2);
  CHECK((without.status() & kStatusAccelUsed) == 0);
  CHECK(without.counters().saturated >= 2);
  // R of the DMF rows follows the high-g noise
  std::array<Eigen::Vector2d, 2> a{Eigen::Vector2d(1, 0), Eigen::Vector2d(2, 0)};
  std::array<bool, 2> ok{true, true};
  ChainCoefficients<2, double> cf;
  cf.setup(p);
  Measurement<double, 2, StateLayout<2>::kDim> m;
  const double var[2] = {4.0, 0.01};
  REQUIRE(accelMeasurement<2, double>(p, cf, with.x(), a, ok, m, var));
  CHECK(m.R(0, 0) == doctest::Approx(4.0));
  CHECK(m.R(1, 1) == doctest::Approx(0.01 + std::cos(with.x()(1)) * std::cos(with.x()(1)) * 4.0 +
                                     std::sin(with.x()(1)) * std::sin(with.x()(1)) * 4.0));
}
