// Per-step instruction count of the estimator core compiled for the boards' CPUs, run under QEMU
// (tools/bench_estimator_arm.sh): Cortex-M7 with double FPU (Teensy 4.1) and Cortex-M4F
// (Feather M4 CAN), with the same flags as the firmware (-O2, -fno-exceptions, no heap).
//
// QEMU runs with -icount shift=0: virtual time advances one step per instruction, and SysTick
// counts virtual time. The ratio is calibrated here with a loop of a known instruction count, so
// the result is in instructions. Instructions are not cycles: the closing report states the
// cycles-per-instruction assumed for each core.
#include <algorithm>
#include <cstdint>
#include <cstdio>

#include <linkfuse_estimator.hpp>

#include "../workload.hpp"

using namespace linkfuse::est;

namespace {

volatile std::uint32_t* const kSysTickCtrl = reinterpret_cast<volatile std::uint32_t*>(0xE000E010u);
volatile std::uint32_t* const kSysTickLoad = reinterpret_cast<volatile std::uint32_t*>(0xE000E014u);
volatile std::uint32_t* const kSysTickVal = reinterpret_cast<volatile std::uint32_t*>(0xE000E018u);

void sysTickStart() {
  *kSysTickLoad = 0x00FFFFFFu;
  *kSysTickVal = 0;
  *kSysTickCtrl = 5u;  // enable, processor clock, no interrupt
}
std::uint32_t now() { return *kSysTickVal; }
std::uint32_t elapsed(std::uint32_t t0, std::uint32_t t1) { return (t0 - t1) & 0x00FFFFFFu; }  // counts down

// 2 instructions per iteration (subs + bne).
__attribute__((noinline)) void knownLoop(std::uint32_t n) {
  __asm volatile(
      "1: subs %0, %0, #1\n"
      "   bne 1b\n"
      : "+r"(n)
      :
      : "cc");
}

double instructionsPerTick() {
  const std::uint32_t n = 2000000;
  const std::uint32_t t0 = now();
  knownLoop(n);
  const std::uint32_t t1 = now();
  return 2.0 * n / double(elapsed(t0, t1));
}

template <int N, typename S, bool kCalib = false>
double instructionsPerStep(double ipt, int blocks) {
  static PlanarEkf<N, S, kCalib> ekf;
  ekf.setup(benchParams<N, S, kCalib>());
  const S dt = S(1e-3);
  constexpr int kBlock = 20;
  static double per_step[64];
  int k = 0;
  for (int w = 0; w < 50; ++w) ekf.step(spinSample<N, S>(k++, dt), dt);  // warm-up
  blocks = std::min(blocks, 64);
  for (int b = 0; b < blocks; ++b) {
    Sample<N, S> samples[kBlock];
    for (auto& s : samples) s = spinSample<N, S>(k++, dt);  // the sample generation is not counted
    const std::uint32_t t0 = now();
    for (const auto& s : samples) ekf.step(s, dt);
    const std::uint32_t t1 = now();
    per_step[b] = double(elapsed(t0, t1)) * ipt / kBlock;
  }
  std::sort(per_step, per_step + blocks);
  return per_step[blocks / 2];
}

template <typename Chain, typename S>
double chainInstructionsPerStep(double ipt, int blocks) {
  using F = typename Chain::template Filter<S>;
  static F ekf;
  c3d::Params3d<S> p;
  ekf.setup(Chain::template spec<S>(), p);
  const c3d::ReferenceMotion<S> ref;
  const S dt = S(1e-3);
  constexpr int kBlock = 10;
  static double per_step[64];
  int k = 0;
  for (int w = 0; w < 20; ++w) ekf.step(chainSample<F, S>(k++, Chain::kImus), ref, dt);  // warm-up
  blocks = std::min(blocks, 64);
  for (int b = 0; b < blocks; ++b) {
    static typename F::Sample samples[kBlock];
    for (auto& s : samples) s = chainSample<F, S>(k++, Chain::kImus);
    const std::uint32_t t0 = now();
    for (const auto& s : samples) ekf.step(s, ref, dt);
    const std::uint32_t t1 = now();
    per_step[b] = double(elapsed(t0, t1)) * ipt / kBlock;
  }
  std::sort(per_step, per_step + blocks);
  return per_step[blocks / 2];
}

}  // namespace

int main() {
  sysTickStart();
  const double ipt = instructionsPerTick();
  std::printf("linkfuse estimator step under QEMU: instructions per step (median of blocks of 20 steps)\n");
  std::printf("calibration: %.3f instructions per SysTick count\n", ipt);
  std::printf("N2f %.0f\n", instructionsPerStep<2, float>(ipt, 25));
#if defined(LINKFUSE_BENCH_DOUBLE)
  std::printf("N2d %.0f\n", instructionsPerStep<2, double>(ipt, 25));
#endif
  std::printf("N6f %.0f\n", instructionsPerStep<6, float>(ipt, 9));
  std::printf("C2f %.0f\n", instructionsPerStep<2, float, true>(ipt, 25));  // the fusion node's build
#if defined(LINKFUSE_BENCH_DOUBLE)
  std::printf("N6d %.0f\n", instructionsPerStep<6, double>(ipt, 9));
#endif
  // 3D chains (rigs/arm5.toml, rigs/dummy12.toml), float
  std::printf("A5f %.0f\n", chainInstructionsPerStep<linkfuse::chains::Arm5, float>(ipt, 9));
  std::printf("D12f %.0f\n", chainInstructionsPerStep<linkfuse::chains::Dummy12, float>(ipt, 5));
  return 0;
}
