// Per-step cost of the estimator core (predict + every update), native build.
//
//   pio run -e native_bench -t exec                 median time per step, N = 2 and 6, float/double
//   .pio/build/native_bench/program --only N6d --steps 2000
//                                                   fixed work for instruction counting, see
//                                                   tools/bench_estimator.sh (callgrind)
//
// Workload: a straight chain spinning at 8 rad/s; every tick carries gyro, accelerometer and both
// magnetometers of every link (the proposed sensor set with the previous-step reference), so
// every update runs every step: the worst case per step.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>

#include <linkfuse_estimator.hpp>

#include "workload.hpp"

using namespace linkfuse::est;

namespace {

// step(k) for k < steps, in batches of 100, each batch timed; returns a checksum of the state
// (first_state() after each batch, so the work is not optimised away) and the median ns per step.
template <typename Step, typename FirstState>
double timedSteps(int steps, bool timed, double* median_ns, Step step, FirstState first_state) {
  constexpr int kBatch = 100;
  static double batch_ns[4096];
  int n_batches = 0;
  double checksum = 0;
  for (int b = 0; b * kBatch < steps; ++b) {
    const auto t0 = std::chrono::steady_clock::now();
    for (int k = b * kBatch; k < std::min(steps, (b + 1) * kBatch); ++k) step(k);
    const auto t1 = std::chrono::steady_clock::now();
    if (timed && n_batches < 4096)
      batch_ns[n_batches++] = std::chrono::duration<double, std::nano>(t1 - t0).count() / kBatch;
    checksum += first_state();
  }
  if (timed && median_ns) {
    std::sort(batch_ns, batch_ns + n_batches);
    *median_ns = batch_ns[n_batches / 2];
  }
  return checksum;
}

template <int N, typename S, bool kCalib = false>
double runSteps(int steps, bool timed, double* median_ns) {
  static PlanarEkf<N, S, kCalib> ekf;  // static: keeps a 24-state filter off the stack
  ekf.setup(benchParams<N, S, kCalib>());
  const S dt = S(1e-3);
  return timedSteps(
      steps, timed, median_ns, [&](int k) { ekf.step(spinSample<N, S>(k, dt), dt); },
      [&] { return double(ekf.x()(0)); });
}

// The 3D chain filter for a rig compiled in from its generated header (rigs/*.toml).
template <typename Chain, typename S>
double runChainSteps(int steps, bool timed, double* median_ns) {
  using F = typename Chain::template Filter<S>;
  static F ekf;
  ekf.setup(Chain::template spec<S>(), c3d::Params3d<S>{});
  const c3d::ReferenceMotion<S> ref;
  const S dt = S(1e-3);
  return timedSteps(
      steps, timed, median_ns, [&](int k) { ekf.step(chainSample<F, S>(k, Chain::kImus), ref, dt); },
      [&] { return double(ekf.x()(0)); });
}

struct Config {
  const char* name;
  double (*run)(int, bool, double*);
};

const Config kConfigs[] = {
    {"N2f", &runSteps<2, float>},
    {"N2d", &runSteps<2, double>},
    {"N6f", &runSteps<6, float>},
    {"N6d", &runSteps<6, double>},
    {"C2f", &runSteps<2, float, true>},
    {"A5f", &runChainSteps<linkfuse::chains::Arm5, float>},
    {"A5d", &runChainSteps<linkfuse::chains::Arm5, double>},
    {"D12f", &runChainSteps<linkfuse::chains::Dummy12, float>},
    {"D12d", &runChainSteps<linkfuse::chains::Dummy12, double>},
};

// State size and filter object size of a config (the memory a build for that chain needs).
int statesOf(const char* name) {
  if (name[0] == 'A') return 3 * linkfuse::chains::Arm5::kDof + 3 * linkfuse::chains::Arm5::kImus;
  if (name[0] == 'D') return 3 * linkfuse::chains::Dummy12::kDof + 3 * linkfuse::chains::Dummy12::kImus;
  return (name[1] - '0') * (name[0] == 'C' ? 6 : 4);
}
size_t bytesOf(const char* name) {
  const bool f = name[std::strlen(name) - 1] == 'f';
  if (name[0] == 'A') return f ? sizeof(linkfuse::chains::Arm5::Filter<float>) : sizeof(linkfuse::chains::Arm5::Filter<double>);
  if (name[0] == 'D') return f ? sizeof(linkfuse::chains::Dummy12::Filter<float>) : sizeof(linkfuse::chains::Dummy12::Filter<double>);
  if (name[0] == 'C') return sizeof(PlanarEkf<2, float, true>);
  if (name[1] == '2') return f ? sizeof(PlanarEkf<2, float>) : sizeof(PlanarEkf<2, double>);
  return f ? sizeof(PlanarEkf<6, float>) : sizeof(PlanarEkf<6, double>);
}

}  // namespace

int main(int argc, char** argv) {
  const char* only = nullptr;
  int steps = 20000;
  for (int i = 1; i + 1 < argc; ++i) {
    if (!std::strcmp(argv[i], "--only")) only = argv[++i];
    else if (!std::strcmp(argv[i], "--steps")) steps = std::atoi(argv[++i]);
  }
  if (only) {  // fixed work, no timing: for callgrind
    for (const auto& c : kConfigs)
      if (!std::strcmp(c.name, only)) {
        std::printf("%s %d steps checksum %.6f\n", c.name, steps, c.run(steps, false, nullptr));
        return 0;
      }
    std::fprintf(stderr, "unknown config %s (N2f N2d N6f N6d C2f A5f A5d D12f D12d)\n", only);
    return 2;
  }
  std::printf("linkfuse estimator step (planar N links: predict + gyro + DMF + coupled-pair previous-step mag, all\n"
              "links; C2: the fusion node's build, N = 2 with the calibration states, field-state magnetometers;\n"
              "A5 / D12: the 3D chain filter for rigs/arm5.toml / rigs/dummy12.toml, every IMU row)\n");
  std::printf("%-6s %8s %14s %12s %12s\n", "config", "states", "median ns/step", "steps/s", "filter bytes");
  for (const auto& c : kConfigs) {
    double median = 0;
    c.run(steps, true, &median);
    std::printf("%-6s %8d %14.0f %12.0f %12zu\n", c.name, statesOf(c.name), median, 1e9 / median, bytesOf(c.name));
  }
  return 0;
}
