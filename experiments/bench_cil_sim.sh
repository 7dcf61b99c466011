#!/usr/bin/env bash
# The bundled model's run of record: sitl bench, CoRL 2017 suite, all six weathers, 3 episodes per task,
# town1 and town2 (experiments/reports/cil_sim/bench_corl2017.{json,md}) and town3 as its own report
# (experiments/reports/cil_sim/bench_town3.{json,md}), with the shipped sim configuration.
#
#   experiments/bench_cil_sim.sh [WORK_DIR]      (default data/bench_cil_sim)
#   MODEL=cand.onnx OUT=WORK_DIR/tables experiments/bench_cil_sim.sh WORK_DIR   (a candidate model; tables there)
#
# The 216 episodes run as 9 processes (town x a pair of weathers) side by side, to use a shared machine's
# cores; each process draws the same start/goal pairs and traffic seeds as one whole run would (make_tasks
# and the episode seeds depend only on town, suite, episodes per task and --seed), so the merged report is
# the one run's. experiments/bench_tables.py merges the parts and prints the README's table.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-data/bench_cil_sim}
bin=${BIN:-.venv/bin}
model=${MODEL:-models/zoo/cil_sim.onnx}
out=${OUT:-experiments/reports/cil_sim}
mkdir -p "$work" "$out"
pids=()
for town in town1 town2 town3; do
  for pair in clear_noon,wet_noon hard_rain_noon,clear_sunset wet_cloudy_noon,soft_rain_sunset; do
    d="$work/${town}_${pair%%,*}"
    [ -f "$d/bench.json" ] && continue
    nice -n 10 "$bin/sitl" bench --model "$model" --suite corl2017 --towns "$town" --weathers "$pair" \
      --episodes-per-task 3 --out "$d" > "$work/${town}_${pair%%,*}.log" 2>&1 &
    pids+=($!)
  done
done
for p in "${pids[@]}"; do wait "$p"; done
"$bin/python" experiments/bench_tables.py --out "$out/bench_corl2017" "$work"/town[12]_*/bench.json
"$bin/python" experiments/bench_tables.py --out "$out/bench_town3" "$work"/town3_*/bench.json
