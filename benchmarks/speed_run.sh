#!/usr/bin/env bash
# The README's speed and abuse figures, one benchmark after another on a quiet machine
# (never beside a training run or the test suite: they would measure each other).
#   benchmarks/speed_run.sh OUT_DIR    (about 8-12 minutes on two cores, plus 3-6 to compile the denoisers once)
set -u
OUT=${1:?usage: benchmarks/speed_run.sh OUT_DIR}
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
mkdir -p "$OUT"
# The compiled denoisers the server runs by default (engine/aot.py; in its default precision,
# engine/precision.py), for two threads (one process) and one (each of --workers 2), and the
# float32 ones throughput.py --compile-ab compares them with: built once, a minute or two each if missing.
for t in 2 1; do
  $PY -m handprior_runtime.cli compile --threads $t >> "$OUT/compile.log" 2>&1
done
$PY -m handprior_runtime.cli compile --threads 2 --precision float32 >> "$OUT/compile.log" 2>&1
$PY benchmarks/throughput.py --quick --backends torch --compile-ab --json "$OUT/throughput.json" > "$OUT/throughput.log" 2>&1
$PY benchmarks/frame_profile.py --sessions 16 --commit 5 --frames 150 --json "$OUT/frame_profile.json" > "$OUT/frame_profile.log" 2>&1
$PY benchmarks/complete_long.py --json "$OUT/complete_long.json" > "$OUT/complete_long.log" 2>&1
for n in 1 4 16; do
  $PY benchmarks/ws_load.py --clients $n --commit 5 --seconds 20 --json "$OUT/ws_$n.json" > "$OUT/ws_$n.log" 2>&1
done
# The same with one server process per core (serve --workers 2): each has its own GIL and engine.
for n in 1 4 16; do
  $PY benchmarks/ws_load.py --clients $n --commit 5 --seconds 20 --workers 2 --json "$OUT/ws_${n}_w2.json" \
    > "$OUT/ws_${n}_w2.log" 2>&1
done
$PY benchmarks/chaos.py --seconds 25 --json "$OUT/chaos.json" > "$OUT/chaos.log" 2>&1
echo "wrote $OUT"
