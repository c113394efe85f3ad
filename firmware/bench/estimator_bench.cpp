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

template <int N, typename S>
double runSteps(int steps, bool timed, double* median_ns) {
  static PlanarEkf<N, S> ekf;  // static: keeps a 24-state filter off the stack
  auto p = sledRigParams<N, S>();
  p.sensors = proposedSensorSet();
  p.sensors.clamp_joint_limits = false;
  ekf.setup(p);
  const S dt = S(1e-3);
  constexpr int kBatch = 100;
  static double batch_ns[4096];
  int n_batches = 0;
  double checksum = 0;
  for (int b = 0; b * kBatch < steps; ++b) {
    const auto t0 = std::chrono::steady_clock::now();
    for (int k = b * kBatch; k < std::min(steps, (b + 1) * kBatch); ++k) {
      ekf.step(spinSample<N, S>(k, dt), dt);
    }
    const auto t1 = std::chrono::steady_clock::now();
    if (timed && n_batches < 4096)
      batch_ns[n_batches++] = std::chrono::duration<double, std::nano>(t1 - t0).count() / kBatch;
    checksum += double(ekf.x()(0));
  }
  if (timed && median_ns) {
    std::sort(batch_ns, batch_ns + n_batches);
    *median_ns = batch_ns[n_batches / 2];
  }
  return checksum;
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
};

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
    std::fprintf(stderr, "unknown config %s (N2f N2d N6f N6d)\n", only);
    return 2;
  }
  std::printf("linkfuse estimator step (predict + gyro + DMF + coupled-pair previous-step mag, all links)\n");
  std::printf("%-6s %8s %14s %12s\n", "config", "states", "median ns/step", "steps/s");
  for (const auto& c : kConfigs) {
    double median = 0;
    c.run(steps, true, &median);
    const int states = (c.name[1] - '0') * 4;
    std::printf("%-6s %8d %14.0f %12.0f\n", c.name, states, median, 1e9 / median);
  }
  return 0;
}
