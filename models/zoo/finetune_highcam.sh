#!/usr/bin/env bash
# The README's 700-frame experiment ("Closed-loop results"): fine-tune the bundled model on 700 expert frames
# from a different camera mount (deploy/vehicles/sim_highcam.toml), rehearsing its own training data
# (models/zoo/cil_sim/rehearsal, found beside the model), then sitl bench before and after on the new camera
# and on the original one. Rerun it whenever models/zoo/cil_sim.onnx changes; the benches of the untuned
# model are kept per model hash, so a rerun with the same model only fine-tunes and benches the result.
#
#   models/zoo/finetune_highcam.sh [WORK_DIR]     (default data/highcam)
#   BIN=.venv/bin THREADS=2 REHEARSE=none models/zoo/finetune_highcam.sh data/highcam_plain   (the failed recipe)
#
# Measured on the project's shared 2-core CPU (README "Closed-loop results"): collect ~30 s; fine-tune and
# benches take minutes on an idle machine and far longer when it is shared (see the README for the figures);
# 4 benches of 24 episodes on a first run, 2 on a rerun with the same model.
set -euo pipefail
cd "$(dirname "$0")/../.."
work=${1:-data/highcam}
bin=${BIN:-.venv/bin}
threads=${THREADS:-2}
rehearse=${REHEARSE:-auto}
epochs=${EPOCHS:-2}
model=models/zoo/cil_sim.onnx
weathers="clear_noon,wet_noon"
bench_args=(--towns town1 --weathers "$weathers" --episodes-per-task 3)
mkdir -p "$work"
sha=$(sha256sum "$model" | cut -c1-12)
stamp() { date -u +%H:%M:%S; }

# 1. Data with the new camera: 4 episodes for training (1,216 frames, the first 700 used), 3 for validation.
[ -d "$work/ft_data" ] || "$bin"/sitl collect --vehicle deploy/vehicles/sim_highcam.toml --town town1 \
  --weathers clear_noon,wet_noon --episodes 4 --fps 10 --seed 31 --out "$work/ft_data"
[ -d "$work/val_data" ] || "$bin"/sitl collect --vehicle deploy/vehicles/sim_highcam.toml --town town1 \
  --weathers clear_noon,wet_noon --episodes 3 --fps 10 --seed 32 --out "$work/val_data"

# 2. The untuned model in closed loop, new camera and original camera (kept per model hash).
for vehicle in sim_highcam sim; do
  out="$work/bench_untuned_${sha}_$vehicle"
  if [ ! -f "$out/bench.json" ]; then
    echo "$(stamp) bench untuned on $vehicle"
    "$bin"/sitl bench --model "$model" --vehicle "$vehicle" "${bench_args[@]}" --out "$out" > "$out.log"
  fi
done

# 3. Fine-tune: the fine-tuning defaults (lr 5e-5, batch 32), steering-first loss, and (new) rehearsal: half
#    of every batch from the bundled model's rehearsal set, balanced by command. 2 epochs, not the default 10:
#    with rehearsal an epoch has twice the steps, and on the shared 2-core CPU one epoch took 10-18 min.
#    EPOCHS=10 runs the default.
ft="$work/ft_${sha}_rehearse_${rehearse}_e$epochs"
if [ ! -f "$ft/model.onnx" ]; then
  rm -rf "$ft"
  echo "$(stamp) finetune -> $ft"
  t0=$SECONDS
  "$bin"/finetune --data "$work/ft_data" --init "$model" --max-frames 700 \
    --val-data "$work/val_data" --loss-weights steer --rehearse "$rehearse" --epochs "$epochs" --threads "$threads" --seed 0 \
    --no-progress --out "$ft"
  echo "finetune took $((SECONDS - t0)) s"
fi

# 4. The fine-tuned model in closed loop, same benches.
for vehicle in sim_highcam sim; do
  out="$ft/bench_$vehicle"
  if [ ! -f "$out/bench.json" ]; then
    echo "$(stamp) bench fine-tuned on $vehicle"
    "$bin"/sitl bench --model "$ft/model.onnx" --vehicle "$vehicle" "${bench_args[@]}" --out "$out" > "$out.log"
  fi
done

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
print("| task | untuned, new camera | fine-tuned + rehearsal, new camera | untuned, original camera | "
      "fine-tuned + rehearsal, original camera |")
print("|---|---|---|---|---|")
for t in tasks + ("all",):
    print("| %s | %s |" % (t, " | ".join(c[t] for c in cols)))
PY
echo "$(stamp) done: $ft/report.md"
