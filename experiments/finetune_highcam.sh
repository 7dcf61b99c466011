#!/usr/bin/env bash
# The README's 700-frame experiment ("Fine-tuning on 700 labelled frames"): fine-tune the bundled model on 700
# expert frames from a different camera mount (deploy/vehicles/sim_highcam.toml), rehearsing its own training
# data (models/zoo/cil_sim/rehearsal, found beside the model), then sitl bench before and after on the new
# camera and on the original one. Rerun it whenever models/zoo/cil_sim.onnx changes: the untuned model's
# benches are kept per model hash, the fine-tune and its benches per model hash and recipe.
#
#   experiments/finetune_highcam.sh [WORK_DIR]            (default data/highcam)
#
# The defaults are the README's "rehearsal, 10 epochs" row: the first 700 frames of the 4 episodes, the
# fine-tuning defaults (lr 5e-5, batch 32, 10 epochs), steering-first loss, half of every batch rehearsed.
# Knobs (environment), with the README's other rows:
#   BIN=.venv/bin       the venv's bin folder
#   THREADS=2           finetune --threads (the README's runs used 1; the last bits differ between counts)
#   PICK=order          which 700 frames are labelled: order = the first 700; command = an equal share per
#                       command, evenly spaced (finetune --max-frames-by command)
#   COVER=0             also record COVER more new-camera episodes with sitl collect --cover (every turn of
#                       the town in turn, seed 33) for the 700 to be picked from
#   EPOCHS=10           finetune --epochs
#   REHEARSE=auto       finetune --rehearse (auto = the set beside the model; none = plain fine-tuning)
#   RATIO=0.5           finetune --rehearse-ratio
#   EXTRA=""            more finetune options, e.g. EXTRA="--freeze perception" or EXTRA="--lr 2e-5"
#   MODEL=models/zoo/cil_sim.onnx   the model to fine-tune (a candidate: give REHEARSE a rehearsal set too)
#
#   PICK=command experiments/finetune_highcam.sh                 700 frames picked by command (4 episodes)
#   PICK=command COVER=8 experiments/finetune_highcam.sh         ... from 11 episodes
#   EPOCHS=2 experiments/finetune_highcam.sh                     issue 19's first try
#   REHEARSE=none experiments/finetune_highcam.sh                no rehearsal (the 12-14 recipe)
#
# Time (README, "Fine-tuning on 700 labelled frames"): on the shared 2-core CPU at load 10-22, collect
# about 1 min per 4 episodes, each 24-episode bench 3-7 min, the fine-tune 25-33 min; 4 benches on a first
# run, 2 on a rerun with the same model.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-data/highcam}
bin=${BIN:-.venv/bin}
threads=${THREADS:-2}
pick=${PICK:-order}
cover=${COVER:-0}
epochs=${EPOCHS:-10}
rehearse=${REHEARSE:-auto}
ratio=${RATIO:-0.5}
extra=${EXTRA:-}
model=${MODEL:-models/zoo/cil_sim.onnx}
highcam=deploy/vehicles/sim_highcam.toml
bench_args=(--towns town1 --weathers clear_noon,wet_noon --episodes-per-task 3)
mkdir -p "$work"
sha=$(sha256sum "$model" | cut -c1-12)
stamp() { date -u +%H:%M:%S; }

# 1. Data with the new camera: 4 episodes (1,216 frames), 3 for validation (1,150 frames, seed 32) and, with
#    COVER, COVER more episodes that drive every turn of the town in turn (seed 33). Runs on a start/goal pair
#    that sitl bench drives are dropped, so the benchmark's own routes stay out of the training data.
[ -d "$work/ft_data" ] || "$bin"/sitl collect --vehicle "$highcam" --town town1 \
  --weathers clear_noon,wet_noon --episodes 4 --fps 10 --seed 31 --out "$work/ft_data"
[ -d "$work/val_data" ] || "$bin"/sitl collect --vehicle "$highcam" --town town1 \
  --weathers clear_noon,wet_noon --episodes 3 --fps 10 --seed 32 --out "$work/val_data"
data=("$work/ft_data")
if [ "$cover" -gt 0 ]; then
  d="$work/ft_cover$cover"
  if [ ! -d "$d" ]; then
    "$bin"/sitl collect --vehicle "$highcam" --town town1 --weathers clear_noon,wet_noon --episodes "$cover" \
      --fps 10 --cover --seed 33 --out "$d"
    "$bin"/python - "$d" <<'PY'
import json, shutil, sys
from pathlib import Path
from sitl.bench import make_tasks
from sitl.world import load_town
bench = {(t.start, t.goal) for t in make_tasks(load_town("town1"), "corl2017", 3, 0)}
for meta in sorted(Path(sys.argv[1]).glob("*/meta.json")):
    route = json.loads(meta.read_text())["route"]
    if (route["start"], route["goal"]) in bench:
        shutil.rmtree(meta.parent)
        print("dropped", meta.parent.name, "(a benchmark start/goal pair)")
PY
  fi
  data+=("$d")
fi

# bench_both MODEL OUT_PREFIX LABEL: the model in closed loop on the new camera and the original one, each
# bench kept in OUT_PREFIX<vehicle> and skipped when it is already there.
bench_both() {
  local vehicle out
  for vehicle in "$highcam" sim; do
    out="$2$(basename "$vehicle" .toml)"
    if [ ! -f "$out/bench.json" ]; then
      echo "$(stamp) bench $3 on $vehicle"
      "$bin"/sitl bench --model "$1" --vehicle "$vehicle" "${bench_args[@]}" --out "$out" > "$out.log"
    fi
  done
}

# 2. The untuned model in closed loop, new camera and original camera (kept per model hash).
bench_both "$model" "$work/bench_untuned_${sha}_" untuned

# 3. Fine-tune: 700 labelled frames (--max-frames 700, picked by PICK), the fine-tuning defaults (lr 5e-5,
#    batch 32), steering-first loss, rehearsal (RATIO of every batch from the bundled model's rehearsal set,
#    balanced by command).
tag="${pick}_c${cover}_r$(basename "$rehearse")_${ratio}_e${epochs}${extra:+_$(echo "$extra" | tr -cs 'a-zA-Z0-9.\n' '_')}"
ft="$work/ft_${sha}_$tag"
if [ ! -f "$ft/model.onnx" ]; then
  rm -rf "$ft"
  echo "$(stamp) finetune -> $ft"
  t0=$SECONDS
  # shellcheck disable=SC2086
  "$bin"/finetune --data "${data[@]}" --init "$model" --max-frames 700 --max-frames-by "$pick" \
    --val-data "$work/val_data" --loss-weights steer --rehearse "$rehearse" --rehearse-ratio "$ratio" \
    --epochs "$epochs" --threads "$threads" --seed 0 $extra --no-progress --out "$ft"
  echo "finetune took $((SECONDS - t0)) s"
fi

# 4. The fine-tuned model in closed loop, same benches.
bench_both "$ft/model.onnx" "$ft/bench_" fine-tuned

# 5. The table.
"$bin"/python - "$work/bench_untuned_${sha}" "$ft/bench" <<'PY'
import json, sys
tasks = ("straight", "one_turn", "navigation", "navigation_dynamic")
def cells(prefix, vehicle):
    rows = json.load(open("%s_%s/bench.json" % (prefix, vehicle)))["table"]
    per = {t: [sum(r["success"] for r in rows if r["task"] == t), sum(r["episodes"] for r in rows if r["task"] == t)]
           for t in tasks}
    per["all"] = [sum(v[0] for v in per.values()), sum(v[1] for v in per.values())]
    return {k: "%.0f%% (%d/%d)" % (100.0 * s / n, s, n) for k, (s, n) in per.items()}
cols = [cells(sys.argv[1], "sim_highcam"), cells(sys.argv[2], "sim_highcam"), cells(sys.argv[1], "sim"),
        cells(sys.argv[2], "sim")]
print("| task | untuned, new camera | fine-tuned, new camera | untuned, original camera | "
      "fine-tuned, original camera |")
print("|---|---|---|---|---|")
for t in tasks + ("all",):
    print("| %s | %s |" % (t, " | ".join(c[t] for c in cols)))
PY
echo "$(stamp) done: $ft/report.md"
