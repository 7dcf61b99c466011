#!/usr/bin/env bash
# Issue 30 item 4: adapt the bundled model to a camera it was not trained on, as a user would
# (experiments/reports/highcam/report.md has the plan, the runs and the results): record the new camera by
# driving (the expert with noise, then the untuned model with the expert taking over), let `finetune select`
# choose 700 frames, keep the recordings' expert labels (the simulator's stand-in for a person labelling),
# fine-tune with the shipped recipe (finetune's defaults, the rehearsal set beside the model), and bench
# untuned and fine-tuned on the new camera and on the original one. The issue bench's routes are kept out of
# every recording (--skip-bench-routes 3).
#
#   experiments/finetune_highcam.sh [VEHICLE.toml] [WORK_DIR]
#       default deploy/vehicles/sim_highcam.toml and data/adapt_<vehicle name>
#
#   nice -n 10 experiments/finetune_highcam.sh deploy/vehicles/sim_lowwide.toml data/lowwide
#
# Each step is skipped when its output is there, so a stopped run goes on where it stopped. A fine-tune the
# gate refuses (worse than its init on its held-out frames) stops the script with finetune's exit status 2.
# Knobs (environment):
#   BIN=.venv/bin                    the venv's bin folder
#   MODEL=models/zoo/cil_sim.onnx    the model to adapt; its rehearsal set is found beside it (cil_sim/rehearsal)
#   SETS="issue heldout"             episode sets to bench (issue: town1, 3 pairs per task; heldout:
#                                    gen:1000100-1000105, 1 pair per task; dev: gen:900001-900003, 2 pairs)
#   BENCH=WORK_DIR/bench             where bench folders go, named SET_MODEL_VEHICLE (kept when already there)
#   TAG=ft                           the fine-tuned model's name in those folders
#   JOBS=2 BATCH=6                   sitl bench --jobs/--batch
#
# Time on the shared 2-core CPU: recording about 10 min, selection 1-2 min, the fine-tune 18-25 min, each
# 24-episode bench 2-4 min and each 48-episode one 4-8 min.
set -euo pipefail
cd "$(dirname "$0")/.."
vehicle=${1:-deploy/vehicles/sim_highcam.toml}
vname=$(basename "$vehicle" .toml)
work=${2:-data/adapt_$vname}
bin=${BIN:-.venv/bin}
model=${MODEL:-models/zoo/cil_sim.onnx}
sets=${SETS:-issue heldout}
bench=${BENCH:-$work/bench}
tag=${TAG:-ft}
jobs=${JOBS:-2}
batch=${BATCH:-6}
[ -f "$vehicle" ] || { echo "finetune_highcam.sh: $vehicle: no such vehicle config" >&2; exit 1; }
[ -f "$model" ] || { echo "finetune_highcam.sh: $model: no such model (set MODEL)" >&2; exit 1; }
mkdir -p "$work/rec" "$bench"
timed() {  # timed NAME COMMAND...: run it, append its wall time to WORK_DIR/walltimes.txt
  local name=$1 t0=$SECONDS
  shift
  echo "$(date -u +%H:%M:%S) $name"
  "$@"
  echo "$name $((SECONDS - t0)) s $(date -u +%H:%M)" >> "$work/walltimes.txt"
}
rec=$work/rec
common=(--vehicle "$vehicle" --town town1 --weathers clear_noon,wet_noon --skip-bench-routes 3)

# 1. Recording: every turn of town1 in turn, then traffic (a third of the episodes behind a slower car), then
#    the untuned model driving with the expert taking over beyond 0.4 m off the lane centre (on-policy data).
[ -d "$rec/town1_cover" ] || timed town1_cover "$bin"/sitl collect "${common[@]}" --episodes 40 --fps 10 \
  --cover --seed 31 --out "$rec/town1_cover"
[ -d "$rec/town1_traffic" ] || timed town1_traffic "$bin"/sitl collect "${common[@]}" --episodes 16 --fps 10 \
  --traffic 6 --lead-cars 0.3 --seed 32 --out "$rec/town1_traffic"
[ -d "$rec/dagger_untuned" ] || timed dagger_untuned "$bin"/sitl collect --policy "$model" "${common[@]}" \
  --episodes 12 --cover --seed 35 --out "$rec/dagger_untuned"

# 2. The 700 frames to label.
[ -f "$rec/sel.json" ] || timed select "$bin"/finetune select "$rec/town1_cover" "$rec/town1_traffic" \
  "$rec/dagger_untuned" --frames 700 --out "$rec/sel.json"

# 3. The shipped recipe: finetune's defaults from the model (the gate decides whether model.onnx is written).
ft=$work/ft
[ -f "$ft/model.onnx" ] || timed finetune "$bin"/finetune --data "$rec/sel.json" --init "$model" --no-progress \
  --out "$ft"

# 4. Closed loop: untuned and fine-tuned, on the new camera and on the original one.
bench_one() {  # bench_one SET MODEL_FILE MODEL_NAME VEHICLE
  local args out
  case $1 in
    issue) args=(--towns town1 --episodes-per-task 3) ;;
    heldout) args=(--towns gen:1000100,gen:1000101,gen:1000102,gen:1000103,gen:1000104,gen:1000105
                   --episodes-per-task 1) ;;
    dev) args=(--towns gen:900001,gen:900002,gen:900003 --episodes-per-task 2) ;;
    *) echo "finetune_highcam.sh: SETS: unknown set $1 (issue, heldout, dev)" >&2; exit 1 ;;
  esac
  out=$bench/$1_$3_$(basename "$4" .toml)
  [ -f "$out/bench.json" ] && return 0
  timed "bench $(basename "$out")" "$bin"/sitl bench --model "$2" --vehicle "$4" "${args[@]}" \
    --weathers clear_noon,wet_noon --jobs "$jobs" --batch "$batch" --out "$out" > "$out.log" 2>&1
}
for s in $sets; do
  for v in "$vehicle" sim; do
    bench_one "$s" "$model" untuned "$v"
    bench_one "$s" "$ft/model.onnx" "$tag" "$v"
  done
done

# 5. The table.
"$bin"/python - "$bench" "$vname" "$tag" $sets <<'PY'
import json, sys
from pathlib import Path
bench, camera, tag, sets = Path(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4:]
def cell(name):
    doc = json.loads((bench / name / "bench.json").read_text())
    s = doc["summary"][0]
    return "%d/%d, pace %.2f" % (s["success"], s["episodes"], s["pace"] or 0.0), s["success"]
print("| set | camera | untuned | fine-tuned |")
print("|---|---|---|---|")
for s in sets:
    for v in (camera, "sim"):
        print("| %s | %s | %s | %s |" % (s, v, cell("%s_untuned_%s" % (s, v))[0], cell("%s_%s_%s" % (s, tag, v))[0]))
    lost = cell("%s_untuned_sim" % s)[1] - cell("%s_untuned_%s" % (s, camera))[1]
    won = cell("%s_%s_%s" % (s, tag, camera))[1] - cell("%s_untuned_%s" % (s, camera))[1]
    print("| %s | %s | lost %d | won back %d |" % (s, camera, lost, won))
PY
