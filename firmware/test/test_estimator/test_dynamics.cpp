// Process model tests.
// Conventions: q_1 is link 1's angle to the base x axis, q_i (i >= 2) link i relative to link i-1;
// theta = cumulative sums; SI units (m, kg, rad, s). What this proves:
//   - M(q) equals the closed form of ../shared/docs/estimator.md for N = 2, and the link-Jacobian
//     construction M = sum m Jv^T Jv + I Jw^T Jw for N = 3 (an independent brute-force build);
//   - C(q, qd) qd equals the closed form for N = 2;
//   - the continuous Jacobian A and the RK4 transition Phi match central finite differences;
//   - undamped free motion conserves energy and angular momentum about the base over 10 s;
//   - joint damping only dissipates.
#include <doctest/doctest.h>

#include <random>

#include "../support/numdiff.hpp"
#include "../support/synthetic.hpp"

using namespace linkfuse::est;
using namespace linkfuse::test;

namespace {

template <int N>
Params<N, double> randomChain(std::mt19937& rng) {
  std::uniform_real_distribution<double> u(0.5, 1.5);
  Params<N, double> p = sledRigParams<N, double>();
  for (int i = 0; i < N; ++i) {
    auto& l = p.links[i];
    l.length_m = 0.25 * u(rng);
    l.mass_kg = 0.5 * u(rng);
    l.com_m = l.length_m * 0.5 * u(rng);
    l.inertia_kg_m2 = l.mass_kg * l.length_m * l.length_m / 12 * u(rng);
  }
  return p;
}

template <int N>
Eigen::Matrix<double, 2 * N, 1> randomState(std::mt19937& rng) {
  std::uniform_real_distribution<double> ua(-3.0, 3.0), ur(-15.0, 15.0);
  Eigen::Matrix<double, 2 * N, 1> z;
  for (int i = 0; i < N; ++i) {
    z(i) = ua(rng);
    z(N + i) = ur(rng);
  }
  return z;
}

template <int N>
Eigen::Matrix<double, 2 * N, 1> contDyn(const ChainCoefficients<N, double>& cf,
                                         const Eigen::Matrix<double, 2 * N, 1>& z) {
  DynamicsEval<N, double> ev;
  evalDynamics<N, double>(cf, z.template head<N>(), z.template tail<N>(), false, ev);
  Eigen::Matrix<double, 2 * N, 1> out;
  out << z.template tail<N>(), ev.qdd;
  return out;
}

template <int N>
void checkJacobians(unsigned seed) {
  std::mt19937 rng(seed);
  double worst_a = 0, worst_phi = 0;
  for (int trial = 0; trial < 20; ++trial) {
    const auto p = randomChain<N>(rng);
    ChainCoefficients<N, double> cf;
    cf.setup(p);
    cf.damping.setConstant(0.01 * trial);
    const auto z = randomState<N>(rng);
    DynamicsEval<N, double> ev;
    evalDynamics<N, double>(cf, z.template head<N>(), z.template tail<N>(), true, ev);
    REQUIRE(ev.ok);
    const auto num_a = centralDiff<2 * N, 2 * N>([&](const auto& zz) { return contDyn<N>(cf, zz); }, z);
    worst_a = std::max(worst_a, relMaxError(ev.A, num_a));
    const double dt = 1e-3;
    Rk4Result<N, double> r;
    rk4Step<N, double>(cf, z, dt, r);
    REQUIRE(r.ok);
    const auto num_phi = centralDiff<2 * N, 2 * N>(
        [&](const auto& zz) {
          Rk4Result<N, double> rr;
          rk4Step<N, double>(cf, zz, dt, rr);
          return rr.z;
        },
        z);
    worst_phi = std::max(worst_phi, relMaxError(r.Phi, num_phi));
  }
  INFO("worst relative error A: " << worst_a << ", Phi: " << worst_phi);
  CHECK(worst_a < 1e-6);
  CHECK(worst_phi < 1e-6);
}

template <int N>
void checkConservation(unsigned seed, double& drift_e, double& drift_l, double dt = 1e-3) {
  std::mt19937 rng(seed);
  const auto p = randomChain<N>(rng);
  ChainCoefficients<N, double> cf;
  cf.setup(p);
  Eigen::Matrix<double, 2 * N, 1> z = randomState<N>(rng);
  double e0, l0;
  energyMomentum<N, double>(cf, z.template head<N>(), z.template tail<N>(), e0, l0);
  drift_e = drift_l = 0;
  const int steps = int(10.0 / dt + 0.5);
  for (int k = 0; k < steps; ++k) {  // 10 s
    Rk4Result<N, double> r;
    rk4Step<N, double>(cf, z, dt, r);
    z = r.z;
    double e, l;
    energyMomentum<N, double>(cf, z.template head<N>(), z.template tail<N>(), e, l);
    drift_e = std::max(drift_e, std::fabs(e - e0) / e0);
    drift_l = std::max(drift_l, std::fabs(l - l0) / std::max(std::fabs(l0), 1e-3));
  }
}

}  // namespace

TEST_CASE("mass matrix and Coriolis term for N = 2 match the estimator page's closed form") {
  // GIVEN the thesis rig  WHEN M and C qd are evaluated at random states  THEN they equal the
  // formulas of ../shared/docs/estimator.md (not the thesis's eq. 4.5).
  std::mt19937 rng(1);
  const auto p = randomChain<2>(rng);
  ChainCoefficients<2, double> cf;
  cf.setup(p);
  const auto& a = p.links[0];
  const auto& b = p.links[1];
  double worst = 0;
  for (int t = 0; t < 50; ++t) {
    const auto z = randomState<2>(rng);
    const double q2 = z(1), qd1 = z(2), qd2 = z(3);
    const auto m = massMatrix<2, double>(cf, z.head<2>());
    Eigen::Matrix2d ref;
    ref(0, 0) = a.inertia_kg_m2 + a.mass_kg * a.com_m * a.com_m + b.inertia_kg_m2 +
                b.mass_kg * (a.length_m * a.length_m + b.com_m * b.com_m +
                             2 * a.length_m * b.com_m * std::cos(q2));
    ref(0, 1) = ref(1, 0) =
        b.inertia_kg_m2 + b.mass_kg * (b.com_m * b.com_m + a.length_m * b.com_m * std::cos(q2));
    ref(1, 1) = b.inertia_kg_m2 + b.mass_kg * b.com_m * b.com_m;
    worst = std::max(worst, (m - ref).cwiseAbs().maxCoeff());
    // C qd from qdd: M qdd = -C qd (no damping)
    DynamicsEval<2, double> ev;
    evalDynamics<2, double>(cf, z.head<2>(), z.tail<2>(), false, ev);
    const double h = b.mass_kg * a.length_m * b.com_m * std::sin(q2);
    const Eigen::Vector2d cqd(-h * (2 * qd1 * qd2 + qd2 * qd2), h * qd1 * qd1);
    worst = std::max(worst, (m * ev.qdd + cqd).cwiseAbs().maxCoeff());
  }
  CHECK(worst < 1e-12);
}

TEST_CASE("mass matrix for N = 3 equals the link-Jacobian construction") {
  std::mt19937 rng(2);
  const auto p = randomChain<3>(rng);
  ChainCoefficients<3, double> cf;
  cf.setup(p);
  double worst = 0;
  for (int t = 0; t < 50; ++t) {
    const Eigen::Vector3d q = randomState<3>(rng).head<3>();
    const Eigen::Vector3d th = cumulative<3, double>(q);
    Eigen::Matrix3d ref = Eigen::Matrix3d::Zero();
    for (int i = 0; i < 3; ++i) {
      // Jv of link i's centre of mass by finite differences of its position in q.
      Eigen::Matrix<double, 2, 3> jv;
      for (int k = 0; k < 3; ++k) {
        Eigen::Vector3d qp = q, qm = q;
        qp(k) += 1e-6;
        qm(k) -= 1e-6;
        const Eigen::Vector2d com(p.links[i].com_m, 0);
        jv.col(k) = (pointWorld<3>(p, cumulative<3, double>(qp), i, com) -
                     pointWorld<3>(p, cumulative<3, double>(qm), i, com)) / 2e-6;
      }
      Eigen::RowVector3d jw = Eigen::RowVector3d::Zero();
      for (int k = 0; k <= i; ++k) jw(k) = 1;
      ref += p.links[i].mass_kg * jv.transpose() * jv + p.links[i].inertia_kg_m2 * jw.transpose() * jw;
    }
    (void)th;
    worst = std::max(worst, (massMatrix<3, double>(cf, q) - ref).cwiseAbs().maxCoeff());
  }
  CHECK(worst < 1e-8);
}

TEST_CASE("continuous Jacobian A and RK4 transition Phi match finite differences, N = 2") {
  checkJacobians<2>(3);
}

TEST_CASE("continuous Jacobian A and RK4 transition Phi match finite differences, N = 3") {
  checkJacobians<3>(4);
}

TEST_CASE("continuous Jacobian A and RK4 transition Phi match finite differences, N = 6") {
  checkJacobians<6>(5);
}

TEST_CASE("undamped free motion conserves energy and angular momentum over 10 s (N = 2, 3)") {
  // Random chains, rates up to 15 rad/s, RK4 at 1 kHz. Stated tolerance: relative drift of
  // energy and momentum below 1e-4 over 10 s; and the drift is RK4's own truncation error, so
  // halving dt must shrink it by about 2^4 (we require > 10x).
  double de, dl, de2, dl2;
  checkConservation<2>(6, de, dl);
  INFO("N=2 energy drift " << de << " momentum drift " << dl);
  CHECK(de < 1e-4);
  CHECK(dl < 1e-4);
  checkConservation<3>(7, de, dl);
  checkConservation<3>(7, de2, dl2, 5e-4);
  INFO("N=3 energy drift " << de << " (dt/2: " << de2 << ") momentum drift " << dl << " (dt/2: " << dl2 << ")");
  CHECK(de < 1e-4);
  CHECK(dl < 1e-4);
  CHECK(de / de2 > 10);
  CHECK(dl / dl2 > 10);
}

TEST_CASE("joint damping dissipates energy monotonically") {
  std::mt19937 rng(8);
  const auto p = randomChain<2>(rng);
  ChainCoefficients<2, double> cf;
  cf.setup(p);
  cf.damping.setConstant(0.002);
  Eigen::Vector4d z = randomState<2>(rng);
  double e_prev, l;
  energyMomentum<2, double>(cf, z.head<2>(), z.tail<2>(), e_prev, l);
  const double e0 = e_prev;
  bool monotone = true;
  for (int k = 0; k < 3000; ++k) {
    Rk4Result<2, double> r;
    rk4Step<2, double>(cf, z, 1e-3, r);
    z = r.z;
    double e;
    energyMomentum<2, double>(cf, z.head<2>(), z.tail<2>(), e, l);
    monotone = monotone && e <= e_prev + 1e-12;
    e_prev = e;
  }
  CHECK(monotone);
  CHECK(e_prev < 0.9 * e0);
}
