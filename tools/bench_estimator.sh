#!/usr/bin/env bash
# Estimator per-step benchmark: median wall time (native build) and, where valgrind is installed,
# instructions per step counted by callgrind (repeatable on a noisy machine).
#   tools/bench_estimator.sh            after: eval "$(../shared/tools/pio-offline)" on our machines
set -euo pipefail
cd "$(dirname "$0")/.."
PIO=${PIO_OFFLINE_PIO:-pio}
"$PIO" run -e native_bench -t exec | sed -n '/^linkfuse estimator step/,/^D12d/p'
BIN=.pio/build/native_bench/program
if command -v valgrind >/dev/null 2>&1; then
  echo
  echo "instructions per step (callgrind: (I(2000 steps) - I(1000 steps)) / 1000)"
  for cfg in N2f N2d N6f N6d C2f; do
    count() {
      valgrind --tool=callgrind --callgrind-out-file=/dev/null "$BIN" --only "$cfg" --steps "$1" 2>&1 |
        sed -n 's/.*refs: *//p' | tr -d ,
    }
    a=$(count 1000)
    b=$(count 2000)
    printf '%-6s %10d\n' "$cfg" $(((b - a) / 1000))
  done
else
  echo "valgrind not installed: no instruction counts"
fi
