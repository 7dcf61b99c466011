#!/usr/bin/env bash
# The bundled model's run of record: sitl bench, CoRL 2017 suite, all six weathers, 3 episodes per task, with
# the shipped sim configuration:
#   town1 and town2                       -> experiments/reports/cil_sim/bench_corl2017.{json,md}
#   town3 (spent: docs/heldout.md)         -> experiments/reports/cil_sim/bench_town3.{json,md}
#   20 held-out generated towns, 1 a task  -> experiments/reports/cil_sim/bench_heldout_gen.{json,md}
# then `make results` rebuilds docs/results.md from them.
#
#   experiments/bench_cil_sim.sh [WORK_DIR]      (default data/bench_cil_sim)
#   MODEL=cand.onnx OUT=WORK_DIR/tables experiments/bench_cil_sim.sh WORK_DIR   (a candidate model; tables there)
#   FULL=1 ... also the thesis's full protocol (25 pairs a task) in town1 and town2 -> experiments/reports/protocol/
#
# Each `sitl bench` runs its episodes in JOBS processes (default 2, the machine's cores) with BATCH episodes
# side by side in each (their frames through the model in one call); the report is the same for any JOBS and
# BATCH (sitl/bench.py, tests/sitl/test_bench_protocol.py).
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-data/bench_cil_sim}
bin=${BIN:-.venv/bin}
model=${MODEL:-models/zoo/cil_sim.onnx}
out=${OUT:-experiments/reports/cil_sim}
jobs=${JOBS:-2}
batch=${BATCH:-6}
mkdir -p "$work" "$out"
bench() {  # NAME TOWNS EPISODES_PER_TASK
  [ -f "$work/$1/bench.json" ] || nice -n 10 "$bin/sitl" bench --model "$model" --suite corl2017 --towns "$2" \
    --weathers all --episodes-per-task "$3" --jobs "$jobs" --batch "$batch" --out "$work/$1" > "$work/$1.log" 2>&1
}
heldout=$(seq -s, -f "gen:%.0f" 1000000 1000019)  # held-out seeds no training or decision used (docs/heldout.md)
bench corl2017 town1,town2 3
bench town3 town3 3
bench heldout_gen "$heldout" 1
for name in corl2017 town3 heldout_gen; do
  cp "$work/$name/bench.json" "$out/bench_$name.json"
  cp "$work/$name/bench.md" "$out/bench_$name.md"
done
if [ "${FULL:-0}" = 1 ]; then
  mkdir -p experiments/reports/protocol
  for town in town1 town2; do
    bench "protocol_$town" "$town" 25
    cp "$work/protocol_$town/bench.json" "experiments/reports/protocol/$town.json"
    cp "$work/protocol_$town/bench.md" "experiments/reports/protocol/$town.md"
  done
fi
"$bin/python" -m experiments.results
