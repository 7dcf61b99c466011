#!/usr/bin/env bash
# Rebuild the bundled model models/zoo/cil_sim.onnx with the project's own pipeline only:
# sitl collect (expert + noise injection, town1, the four training weathers) -> finetune --arch cil from
# scratch -> six continuation stages (no stage 7: tried, not shipped) -> export (done by finetune). Retrain whenever the renderer, the
# camera config (deploy/vehicles/sim.toml) or the model contract changes. See models/zoo/README.md.
#
#   experiments/train_cil_sim.sh [WORK_DIR]      (default data/zoo; about 95 min on 2 free CPU cores)
#
# Issue 18: these weights alone drive at about 0.55 m/s (pace 0.28 against the expert); the expert's pace
# comes from deploy/vehicles/sim.toml's [governor], not from a retrained model (the data fix,
# sitl collect --cruise 2.0 --speed-noise-fraction 0.15 --end-radius 2, is in experiments/reports/cil_sim/investigations.md, "Pace").
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-data/zoo}
bin=.venv/bin
mkdir -p "$work"

# 24.5k frames: 16 episodes at the camera rate (20 fps) and 32 at 10 fps for more routes per frame.
[ -d "$work/town1_train" ] || $bin/sitl collect --town town1 --weathers train --episodes 16 --out "$work/town1_train" --seed 11
[ -d "$work/town1_train_b" ] || $bin/sitl collect --town town1 --weathers train --episodes 32 --fps 10 --out "$work/town1_train_b" --seed 12
data=("$work/town1_train" "$work/town1_train_b")

# Stage 1: from scratch, coiltraine defaults (batch 120, lr 2e-4, dropout 0.3/0.5), half conv width.
# The bundled model was taken at epoch 4 of this stage (validation loss 0.0817).
$bin/finetune --data "${data[@]}" --arch cil --width 0.5 --epochs 4 --threads 2 --seed 1 --no-progress --out "$work/stage1"
# Stage 2: smaller batches = 4x the optimizer steps per epoch (stage 1 made only ~640 steps).
$bin/finetune --data "${data[@]}" --init "$work/stage1/ckpt.pt" --batch-size 32 --lr 3e-4 --epochs 3 --patience 2 \
  --threads 2 --seed 1 --no-progress --out "$work/stage2"
# Stage 3: steering-first loss and light dropout: the sim's steer labels are small (|steer| median 0.015)
# and L1 with heavy dropout kept FOLLOW's steering near zero, so the truck left the road on the first curve.
$bin/finetune --data "${data[@]}" --init "$work/stage2/ckpt.pt" --batch-size 32 --lr 3e-4 --epochs 5 --patience 2 \
  --loss-weights steer --arch-set branch_dropout=0.1 --arch-set join_dropout=0.1 --arch-set speed_fc_dropout=0.1 \
  --arch-set image_fc_dropout=0.1 --threads 2 --seed 1 --no-progress --out "$work/stage3"
# Stage 4: traffic and the F intersection. 24 episodes through F (where stage 3 left the road) and 24 with six
# reacting cars, 40% of them behind a slower car (the expert brakes for it); gas gets a larger loss share
# (stage 3 drove at ~0.6 m/s where the expert cruised at 1.2-2.8).
[ -d "$work/town1_f" ] || $bin/sitl collect --town town1 --weathers train --episodes 24 --fps 10 --through F --out "$work/town1_f" --seed 21
[ -d "$work/town1_traffic" ] || $bin/sitl collect --town town1 --weathers train --episodes 24 --fps 10 --traffic 6 --lead-cars 0.4 \
  --out "$work/town1_traffic" --seed 22
data+=("$work/town1_f" "$work/town1_traffic")
arch_sets=(--arch-set branch_dropout=0.1 --arch-set join_dropout=0.1 --arch-set speed_fc_dropout=0.1 --arch-set image_fc_dropout=0.1)
$bin/finetune --data "${data[@]}" --init "$work/stage3/ckpt.pt" --batch-size 32 --lr 1e-4 --epochs 2 --patience 2 \
  --loss-weights steer=0.6,gas=0.35,brake=0.05 "${arch_sets[@]}" --threads auto --seed 1 --no-progress --out "$work/stage4"
# Stage 5: the sharp right turn at F from the diagonal road, which stage 4 still missed at sunset. Random
# shortest-path routes take it almost never (10 of town1's 2,450 place pairs); --cover --through F:RIGHT
# balances F's four right-turn approaches. Runs on a start/goal pair that the README's sitl bench drives are
# dropped, so the benchmark's own routes stay out of the training data.
for seed in 26 27; do
  d="$work/town1_fr_s$seed"
  if [ ! -d "$d" ]; then
    $bin/sitl collect --town town1 --weathers train --episodes 30 --fps 10 --cover --through F:RIGHT --out "$d" --seed $seed
    $bin/python - "$d" <<'PY'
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
done
$bin/finetune --data "${data[@]}" --init "$work/stage4/ckpt.pt" --batch-size 32 --lr 1e-4 --epochs 1 \
  --loss-weights steer=0.6,gas=0.35,brake=0.05 "${arch_sets[@]}" --threads auto --seed 1 --no-progress --out "$work/stage5"
# Stage 6 (issue 18): following a car. The stage-5 model drove into a slower car ahead at cruise speed (its
# speed head did not change with the car, and the gas and brake branches follow the speed input). 120 short
# episodes (12 s at 10 fps) with six reacting cars, 75% of them starting behind a slower car 4-8 m ahead on
# the truck's own route, so most hold an approach and a slow-down; benchmark start/goal pairs skipped. Then
# two epochs on all seven collections (the old data keeps the steering where it was; a rehearsal-only run,
# finetune's default, made the RIGHT turns worse), with a larger speed-head share: postprocess.slow_down
# (deploy/vehicles/sim.toml) brakes on the speed head's prediction.
[ -d "$work/town1_lead" ] || $bin/sitl collect --town town1 --weathers train --episodes 120 --fps 10 --traffic 6 --lead-cars 0.75 \
  --frames-per-episode 120 --skip-bench-routes 3 --out "$work/town1_lead" --seed 41
data+=("$work/town1_lead")
$bin/finetune --data "${data[@]}" --init "$work/stage5/model.onnx" --rehearse none --batch-size 32 --lr 1e-4 --epochs 2 \
  --loss-weights steer=0.6,gas=0.35,brake=0.05,speed=0.15 "${arch_sets[@]}" --threads 2 --seed 1 --no-progress --out "$work/stage6"
# Stage 8 (issue 18): town3's Y fork. town1 has no fork; town4 (town1's looks, two Y forks at 35 and 60 degrees)
# does. Its runs train the steering only (--steer-only: town4's traffic is not town1's, and its gas labels
# moved the speed behaviour in stage 7), and the image pathway and speed head stay as stage 6 left them
# (--freeze perception+speed): unfrozen, the same data also sped the model up (stage 8 without the freeze,
# pace 1.01) and it met town1's and town2's cars at other moments. One epoch (5 min at 429 frames/s).
# (Stage 7 / 7b, tried and not shipped, are in experiments/reports/cil_sim/investigations.md, "Junction variety".)
[ -d "$work/town4_forks" ] || $bin/sitl collect --town town4 --weathers train --episodes 40 --fps 10 --cover --through P,Q \
  --traffic 2 --out "$work/town4_forks" --seed 61
[ -d "$work/town4_cover" ] || $bin/sitl collect --town town4 --weathers train --episodes 12 --fps 10 --cover --traffic 2 \
  --out "$work/town4_cover" --seed 62
data+=("$work/town4_forks" "$work/town4_cover")
$bin/finetune --data "${data[@]}" --steer-only "$work/town4_forks" "$work/town4_cover" --freeze perception+speed \
  --init "$work/stage6/model.onnx" --rehearse none --batch-size 32 --lr 1e-4 --epochs 1 \
  --loss-weights steer=0.6,gas=0.35,brake=0.05,speed=0.15 "${arch_sets[@]}" --threads 2 --seed 1 --no-progress --out "$work/stage8"
cp "$work/stage8/model.onnx" models/zoo/cil_sim.onnx
# The rehearsal set shipped beside the model (finetune --rehearse auto): a command-balanced sample of the
# stage-8 training runs and of the runs stage 8 held out (the same split: same --data order, fraction 0.2, seed 1).
# Its town4 frames train every term in a later fine-tune (they are the expert's labels in 2-car traffic).
rm -rf models/zoo/cil_sim/rehearsal
$bin/finetune rehearsal-set --model models/zoo/cil_sim.onnx --data "${data[@]}" --val-fraction 0.2 --seed 1 \
  --out models/zoo/cil_sim/rehearsal
$bin/sitl bench --model models/zoo/cil_sim.onnx --suite corl2017 --towns town1,town2 --weathers all \
  --episodes-per-task 3 --out "$work/bench"
echo "new bundled model: models/zoo/cil_sim.onnx; update models/zoo/README.md from $work/stage*/report.md and $work/bench/bench.md"
