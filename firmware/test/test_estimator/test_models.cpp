// Measurement model tests.
// Conventions: link frame x along the link (proximal -> distal), y in the plane, z up; readings
// in sensor axes, mounting rotations from params; innovation y = z - h(x) and H = dh/dx, so for
// every model (including the state-dependent DMF pseudo-measurement) H = -dy/dx. What this proves:
//   - every H equals central finite differences of its innovation, N = 2 and N = 3, random states;
//   - the DMF model value equals an independent forward-kinematics acceleration (ideal and
//     off-ideal mounts), and its R carries the row correlation -cos(q_i) sigma^2;
//   - the coupled pair cancels a common offset, keeps a differential one, and reports the
//     heading uncertainty sigma_f/|f|.
#include <doctest/doctest.h>

#include <random>

#include "../support/numdiff.hpp"
#include "../support/synthetic.hpp"

using namespace linkfuse::est;
using namespace linkfuse::test;

namespace {

template <int N, bool kCalib = false>
using X = Eigen::Matrix<double, StateLayout<N, kCalib>::kDim, 1>;

template <int N, bool kCalib = false>
X<N, kCalib> randomFullState(std::mt19937& rng) {
  using L = StateLayout<N, kCalib>;
  std::uniform_real_distribution<double> ua(-3, 3), ur(-12, 12), ub(-0.05, 0.05);
  X<N, kCalib> x;
  for (int i = 0; i < N; ++i) {
    x(L::angle(i)) = ua(rng);
    x(L::rate(i)) = ur(rng);
    x(L::gyroBias(i)) = ub(rng);
    if constexpr (kCalib) {
      x(L::gyroScale(i)) = ub(rng);                 // scale errors of a few percent
      x(L::accelOffset(i)) = 20 * ub(rng);          // offsets up to 1 m/s^2
    }
    x(L::clone(i)) = ua(rng);
  }
  return x;
}

template <int N>
std::array<Eigen::Vector2d, N> randomAccels(std::mt19937& rng) {
  std::uniform_real_distribution<double> u(-80, 80);
  std::array<Eigen::Vector2d, N> a;
  for (auto& v : a) v = Eigen::Vector2d(u(rng), u(rng));
  return a;
}

// kCalib: with the accelerometer offset states, applied to a random subset of the IMUs (the
// others' readings stand for the high-g part's, which the states do not describe).
template <int N, bool kCalib = false>
void accelJacobian(Params<N, double> p, unsigned seed) {
  constexpr int D = StateLayout<N, kCalib>::kDim;
  std::mt19937 rng(seed);
  ChainCoefficients<N, double> cf;
  cf.setup(p);
  std::array<bool, N> ok;
  ok.fill(true);
  double worst = 0;
  int offset_columns = 0;
  for (int t = 0; t < 20; ++t) {
    const auto x = randomFullState<N, kCalib>(rng);
    const auto a = randomAccels<N>(rng);
    std::array<bool, N> bno;
    for (auto& b : bno) b = (rng() % 4) != 0;
    Measurement<double, N, D> m;
    REQUIRE(accelMeasurement<N, double>(p, cf, x, a, ok, m, nullptr, &bno));
    const auto num = centralDiff<N, D>(
        [&](const X<N, kCalib>& xx) {
          Measurement<double, N, D> mm;
          accelMeasurement<N, double>(p, cf, xx, a, ok, mm, nullptr, &bno);
          return Eigen::Matrix<double, N, 1>(-mm.y);
        },
        x);
    worst = std::max(worst, relMaxError(m.H, num));
    if constexpr (kCalib)
      for (int k = 0; k < N; ++k) {
        const bool nonzero = m.H.col(StateLayout<N, kCalib>::accelOffset(k)).norm() > 0;
        CHECK(nonzero == bno[k]);  // an offset state enters only through its own reading
        offset_columns += nonzero;
      }
  }
  INFO("worst relative H error " << worst);
  CHECK(worst < 1e-6);
  if (kCalib) CHECK(offset_columns > 0);
}

template <int N, bool kCalib>
void gyroJacobian(unsigned seed) {
  constexpr int D = StateLayout<N, kCalib>::kDim;
  std::mt19937 rng(seed);
  const auto p = sledRigParams<N, double>();
  std::array<bool, N> use;
  use.fill(true);
  const Eigen::Matrix<double, N, 1> z = Eigen::Matrix<double, N, 1>::Random();
  const auto x = randomFullState<N, kCalib>(rng);
  Measurement<double, N, D> m;
  gyroMeasurement<N, double>(p, x, z, use, m);
  const auto num = centralDiff<N, D>(
      [&](const X<N, kCalib>& xx) {
        Measurement<double, N, D> mm;
        gyroMeasurement<N, double>(p, xx, z, use, mm);
        return Eigen::Matrix<double, N, 1>(-mm.y);
      },
      x);
  CHECK(relMaxError(m.H, num) < 1e-8);
}

template <int N>
void magJacobian(MagModel model, unsigned seed) {
  std::mt19937 rng(seed);
  double worst = 0;
  for (int t = 0; t < 20; ++t) {
    const auto x = randomFullState<N>(rng);
    const Eigen::Vector2d z = Eigen::Vector2d::Random() * 30, ref = Eigen::Vector2d::Random() * 30;
    for (int link = 0; link < N; ++link) {
      Measurement<double, 2, StateLayout<N>::kDim> m;
      magMeasurement<N, double>(x, link, model, z, 0.36, ref, 0.04, m);
      const auto num = centralDiff<2, StateLayout<N>::kDim>(
          [&](const X<N>& xx) {
            Measurement<double, 2, StateLayout<N>::kDim> mm;
            magMeasurement<N, double>(xx, link, model, z, 0.36, ref, 0.04, mm);
            return Eigen::Vector2d(-mm.y);
          },
          x);
      worst = std::max(worst, relMaxError(m.H, num));
      if (model == MagModel::kPreviousStep) CHECK(m.H.col(StateLayout<N>::clone(link)).norm() > 0);
    }
  }
  CHECK(worst < 1e-7);
}

// Off-ideal mounts: IMUs short of the joints and off the link axis, so the model needs alpha.
template <int N>
Params<N, double> offsetMounts() {
  auto p = sledRigParams<N, double>();
  for (int i = 0; i < N; ++i) p.imu[i].pos_link_m << 0.8 * p.links[i].length_m, 0.015 * (i + 1);
  return p;
}

}  // namespace

TEST_CASE("gyro H matches finite differences (N = 2, 3; with and without scale states)") {
  gyroJacobian<2, false>(11);
  gyroJacobian<3, false>(12);
  gyroJacobian<2, true>(13);
  gyroJacobian<3, true>(14);
}

TEST_CASE("DMF accelerometer H matches finite differences, N = 2, thesis mounting") {
  accelJacobian<2>(sledRigParams<2, double>(), 13);
}

TEST_CASE("DMF accelerometer H matches finite differences, N = 3, thesis mounting") {
  accelJacobian<3>(sledRigParams<3, double>(), 14);
}

TEST_CASE("DMF accelerometer H matches finite differences, N = 2 and 3, off-joint mounts") {
  accelJacobian<2>(offsetMounts<2>(), 15);
  accelJacobian<3>(offsetMounts<3>(), 16);
}

TEST_CASE("DMF accelerometer H with the accelerometer offset states matches finite differences") {
  accelJacobian<2, true>(sledRigParams<2, double>(), 22);
  accelJacobian<3, true>(sledRigParams<3, double>(), 23);
  accelJacobian<3, true>(offsetMounts<3>(), 24);
}

TEST_CASE("magnetometer H matches finite differences: initial and previous-step reference") {
  magJacobian<2>(MagModel::kInitialReference, 17);
  magJacobian<3>(MagModel::kInitialReference, 18);
  magJacobian<2>(MagModel::kPreviousStep, 19);
  magJacobian<3>(MagModel::kPreviousStep, 20);
}

TEST_CASE("field-state magnetometer H matches finite differences; the innovation wraps at pi") {
  std::mt19937 rng(31);
  double worst = 0;
  for (int t = 0; t < 20; ++t) {
    const auto x = randomFullState<3>(rng);
    const Eigen::Vector2d z = Eigen::Vector2d::Random() * 30;
    for (int link = 0; link < 3; ++link) {
      Measurement<double, 1, StateLayout<3>::kDim> m;
      REQUIRE(magHeadingMeasurement<3, double>(x, link, z, 0.36, m));
      const auto num = centralDiff<1, StateLayout<3>::kDim>(
          [&](const X<3>& xx) {
            Measurement<double, 1, StateLayout<3>::kDim> mm;
            magHeadingMeasurement<3, double>(xx, link, z, 0.36, mm);
            // differentiate the unwrapped innovation around this point
            return Eigen::Matrix<double, 1, 1>(-(m.y(0) + wrapPi(mm.y(0) - m.y(0))));
          },
          x);
      worst = std::max(worst, relMaxError(m.H, num));
      CHECK(std::abs(m.y(0)) <= M_PI);
      CHECK(m.R(0, 0) == doctest::Approx(0.36 / z.squaredNorm()));
    }
  }
  INFO("worst relative H error " << worst);
  CHECK(worst < 1e-6);
  CHECK(wrapPi(3 * M_PI / 2) == doctest::Approx(-M_PI / 2));
  CHECK(wrapPi(-3 * M_PI / 2) == doctest::Approx(M_PI / 2));
}

TEST_CASE("DMF model equals forward-kinematics accelerations (noise-free readings)") {
  // GIVEN readings generated from positions differentiated numerically  WHEN the model is
  // evaluated at the true state  THEN the innovation is zero, for ideal and off-joint mounts.
  std::mt19937 rng(21);
  for (int variant = 0; variant < 2; ++variant) {
    const auto p = variant == 0 ? sledRigParams<3, double>() : offsetMounts<3>();
    ChainCoefficients<3, double> cf;
    cf.setup(p);
    double worst = 0;
    for (int t = 0; t < 20; ++t) {
      Truth<3> tr;
      tr.z = X<3>::Random().head<6>() * 3;
      tr.bias.setZero();
      SensorTruthOptions o;
      o.noise = false;
      const auto s = makeSample<3>(p, cf, tr, rng, o);
      std::array<Eigen::Vector2d, 3> a;
      for (int i = 0; i < 3; ++i) a[i] = (p.imu[i].R_link_sensor * s.accel_m_s2[i]).head<2>();
      X<3> x = X<3>::Zero();
      x.head<6>() = tr.z;
      std::array<bool, 3> ok{true, true, true};
      Measurement<double, 3, StateLayout<3>::kDim> m;
      REQUIRE(accelMeasurement<3, double>(p, cf, x, a, ok, m));
      worst = std::max(worst, m.y.cwiseAbs().maxCoeff());
    }
    INFO("variant " << variant << " worst innovation " << worst << " m/s^2");
    CHECK(worst < 1e-4);
  }
}

TEST_CASE("DMF pseudo-measurement noise is built from the raw accelerometer covariance") {
  const auto p = sledRigParams<3, double>();
  ChainCoefficients<3, double> cf;
  cf.setup(p);
  X<3> x = X<3>::Zero();
  x(1) = 0.7;
  x(2) = -0.4;
  std::array<Eigen::Vector2d, 3> a{Eigen::Vector2d(1, 2), Eigen::Vector2d(3, 4), Eigen::Vector2d(5, 6)};
  std::array<bool, 3> ok{true, true, true};
  Measurement<double, 3, StateLayout<3>::kDim> m;
  REQUIRE(accelMeasurement<3, double>(p, cf, x, a, ok, m));
  const double v = p.accel_noise_m_s2 * p.accel_noise_m_s2;
  CHECK(m.R(0, 0) == doctest::Approx(v));
  CHECK(m.R(1, 1) == doctest::Approx(2 * v));
  CHECK(m.R(1, 0) == doctest::Approx(-std::cos(0.7) * v));
  CHECK(m.R(2, 1) == doctest::Approx(-std::cos(-0.4) * v));
  CHECK(m.R(2, 0) == doctest::Approx(0.0));
  // A missing IMU 2 removes rows 2 and 3 exactly (zero H, zero innovation, decoupled R).
  ok[1] = false;
  REQUIRE(accelMeasurement<3, double>(p, cf, x, a, ok, m));
  CHECK(m.H.row(1).isZero());
  CHECK(m.H.row(2).isZero());
  CHECK(m.R(1, 0) == 0.0);
  CHECK(m.R(2, 1) == 0.0);
  CHECK(m.H.row(0).norm() >= 0.0);
}

TEST_CASE("DMF observes the rate magnitude only: H vanishes at zero rate") {
  const auto p = sledRigParams<2, double>();
  ChainCoefficients<2, double> cf;
  cf.setup(p);
  X<2> x = X<2>::Zero();
  std::array<Eigen::Vector2d, 2> a{Eigen::Vector2d::Zero(), Eigen::Vector2d::Zero()};
  std::array<bool, 2> ok{true, true};
  Measurement<double, 2, StateLayout<2>::kDim> m;
  REQUIRE(accelMeasurement<2, double>(p, cf, x, a, ok, m));
  CHECK(m.H.block<2, 2>(0, 2).norm() == doctest::Approx(0.0));
  // h is even in omega: +w and -w predict the same reading.
  x(2) = 5;
  accelMeasurement<2, double>(p, cf, x, a, ok, m);
  const Eigen::Vector2d y_pos = m.y;
  x(2) = -5;
  accelMeasurement<2, double>(p, cf, x, a, ok, m);
  CHECK((m.y - y_pos).norm() < 1e-12);
  CHECK(y_pos(0) == doctest::Approx(0.25 * 25));  // z = 0, h = -l w^2
}

TEST_CASE("coupled pair cancels a common offset and keeps a differential one") {
  const Eigen::Vector2d f(18, -7), common(25, -40), diff(3, 1);
  // B turned 180 deg about z sees -f in its own in-plane axes.
  auto r = coupledPair<double>(f + common, -f + common, 0.36, 0.36);
  CHECK((r.field_a - f).norm() < 1e-12);
  CHECK((r.common_offset - common).norm() < 1e-12);
  r = coupledPair<double>(f + common + diff, -f + common, 0.36, 0.36);
  CHECK((r.field_a - (f + 0.5 * diff)).norm() < 1e-12);  // half the differential offset leaks
  CHECK(r.field_var_uT2 == doctest::Approx(0.18));
}

TEST_CASE("coupled pair heading and its tangent-cone uncertainty") {
  const Eigen::Vector2d f(30, 40);  // |f| = 50
  const auto r = coupledPair<double>(f, -f, 1.0, 1.0);
  CHECK(r.heading_rad == doctest::Approx(std::atan2(40.0, 30.0)));
  CHECK(r.heading_sigma_rad == doctest::Approx(std::asin(std::sqrt(0.5) / 50)));
  CHECK(r.heading_sigma_rad == doctest::Approx(std::sqrt(0.5) / 50).epsilon(1e-3));
}

TEST_CASE("the thesis's weighted common mode leaks the field when the variances differ") {
  const Eigen::Vector2d f(20, 0), c(5, 5);
  const Eigen::Vector2d eq = thesisCommonMode<double>(f + c, -f + c, 1.0, 1.0);
  CHECK((eq - c).norm() < 1e-12);
  const Eigen::Vector2d uneq = thesisCommonMode<double>(f + c, -f + c, 1.0, 3.0);
  // alpha = 3/4: (2 alpha - 1) f = f/2 leaks into the offset; the unweighted mean does not.
  CHECK((uneq - (c + 0.5 * f)).norm() < 1e-12);
  CHECK((coupledPair<double>(f + c, -f + c, 1.0, 3.0).common_offset - c).norm() < 1e-12);
}
