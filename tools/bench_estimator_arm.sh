#!/usr/bin/env bash
# Estimator per-step cost on the boards' CPUs: the core compiled by Debian's arm-none-eabi-gcc
# with the firmware's flags, run under QEMU (mps2-an500 = Cortex-M7 with double FPU like the
# Teensy 4.1's i.MX RT1062; mps2-an386 = Cortex-M4F like the Feather's SAME51), instructions per
# step counted with -icount (firmware/bench/arm/bench_arm.cpp), then the share of the sample
# period at the configured rates.
#
#   tools/bench_estimator_arm.sh [TEENSY_RATE_HZ [FEATHER_RATE_HZ]]      default 1000 500
#
# Needs: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi libstdc++-arm-none-eabi-newlib
#        qemu-system-arm libeigen3-dev
# Only our own code is built (no board core): this is not a board build.
set -euo pipefail
cd "$(dirname "$0")/.."
TEENSY_HZ=${1:-1000}
FEATHER_HZ=${2:-500}
for t in arm-none-eabi-g++ qemu-system-arm; do
  command -v "$t" >/dev/null || { echo "bench_estimator_arm: $t not installed (see the header of $0)" >&2; exit 2; }
done
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
COMMON="-std=gnu++17 -O2 -fno-exceptions -fno-rtti -DNDEBUG -DEIGEN_NO_MALLOC -DEIGEN_GEMM_TO_COEFFBASED_THRESHOLD=200
        -Wall -Wextra -Ifirmware/lib/linkfuse_estimator/src -I/usr/include/eigen3"
build() {  # name cpu-flags extra
  arm-none-eabi-gcc -O2 $2 -c firmware/bench/arm/startup.c -o "$OUT/$1-startup.o"
  arm-none-eabi-g++ $COMMON $2 $3 -c firmware/bench/arm/bench_arm.cpp -o "$OUT/$1-bench.o"
  arm-none-eabi-g++ $2 -T firmware/bench/arm/mps2.ld --specs=rdimon.specs -Wl,--gc-sections \
    "$OUT/$1-startup.o" "$OUT/$1-bench.o" -o "$OUT/$1.elf"
}
run() {  # machine elf
  timeout 600 qemu-system-arm -M "$1" -nographic -semihosting-config enable=on,target=native -icount shift=0 -kernel "$2"
}
build m7 "-mthumb -mcpu=cortex-m7 -mfpu=fpv5-d16 -mfloat-abi=hard" "-DLINKFUSE_BENCH_DOUBLE"
build m4 "-mthumb -mcpu=cortex-m4 -mfpu=fpv4-sp-d16 -mfloat-abi=hard" ""
run mps2-an500 "$OUT/m7.elf" > "$OUT/m7.txt"
run mps2-an386 "$OUT/m4.elf" > "$OUT/m4.txt"
# Cycles per instruction are assumptions, not measured: M7 dual-issue from ITCM/DTCM (Teensy
# runs code from ITCM) ~1.0; M4F from flash behind the SAME51 cache ~1.3.
python3 - "$OUT" "$TEENSY_HZ" "$FEATHER_HZ" <<'PY'
import sys
out, teensy_hz, feather_hz = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
def read(name):
    return {l.split()[0]: float(l.split()[1]) for l in open(f"{out}/{name}.txt") if l[:1] in "NCAD" and l.split()[0][-1] in "fd"}
# planar N links: 4N states; 3D chains (rigs/*.toml): 3 DoF + 3 per IMU
STATES = {"A5": 3 * 5 + 3 * 2, "D12": 3 * 12 + 3 * 5}
m7, m4 = read("m7"), read("m4")
boards = [("Teensy 4.1 (M7 600 MHz, CPI 1.0)", m7, 600e6, 1.0, teensy_hz),
          ("Feather M4 CAN (M4F 120 MHz, CPI 1.3)", m4, 120e6, 1.3, feather_hz)]
print("estimator step: planar N-link (predict + gyro + DMF + coupled-pair magnetometers, every link, every step);")
print("  C2: the fusion node's build (N = 2, calibration states, field-state magnetometers, all options on)")
print("  A5 / D12: 3D chain filter for rigs/arm5.toml (5 DoF) / rigs/dummy12.toml (12 DoF), every IMU row every step")
print(f"{'board':40s} {'config':6s} {'states':>6s} {'instr/step':>11s} {'us/step':>8s} {'rate Hz':>8s} {'share':>7s} {'max Hz':>8s}")
for name, counts, hz, cpi, rate in boards:
    for cfg, n in counts.items():
        us = n * cpi / hz * 1e6
        states = STATES.get(cfg[:-1], int(cfg[1:-1] or 0) * (6 if cfg[0] == "C" else 4))
        print(f"{name:40s} {cfg:6s} {states:6d} {n:11.0f} {us:8.1f} {rate:8.0f} {us * 1e-6 * rate:7.1%} {1e6 / us:8.0f}")
PY
