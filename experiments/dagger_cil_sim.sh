#!/usr/bin/env bash
# A DAgger round for the bundled model (issue 18: the turns lost at cruise speed): the model drives town1's
# training weathers in the benchmark's closed loop (sitl collect --policy, sitl/dagger.py), the expert labels
# every frame it saw, and the model is trained further on its original data plus these on-policy runs.
#
#   experiments/dagger_cil_sim.sh [WORK_DIR] [MODEL]     (default data/dagger, models/zoo/cil_sim.onnx)
#
# Only town1 and the four training weathers: town2, town3 and the two test weathers stay held out, and
# --skip-bench-routes 3 keeps the benchmark's own town1 start/goal pairs out of the data. The result is
# WORK_DIR/round1/model.onnx; experiments/reports/cil_sim/investigations.md has the measurements.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-data/dagger}
model=${2:-models/zoo/cil_sim.onnx}
bin=${BIN:-.venv/bin}
zoo=${ZOO:-data/zoo}
mkdir -p "$work"

# 1. On-policy runs, every turn of the town in turn (--cover); the expert takes over beyond 0.4 m off the
#    lane centre and drives 20% of the time in 1-3 s spells (DAgger's beta), so the data holds the model's own
#    states, the way back from them, and some of the expert's. Half with six cars, 40% behind a slower car.
[ -d "$work/policy_cover" ] || "$bin"/sitl collect --policy "$model" --town town1 --weathers train --episodes 48 \
  --cover --skip-bench-routes 3 --expert-share 0.2 --seed 41 --out "$work/policy_cover"
[ -d "$work/policy_traffic" ] || "$bin"/sitl collect --policy "$model" --town town1 --weathers train --episodes 32 \
  --traffic 6 --lead-cars 0.4 --skip-bench-routes 3 --expert-share 0.2 --seed 42 --out "$work/policy_traffic"

# 2. Continue the model's training (stage 5's settings: batch 32, lr 1e-4, steer-first loss, dropout 0.1) on
#    the aggregate: its own training data (experiments/train_cil_sim.sh's six collections) and the new runs.
data=("$zoo/town1_train" "$zoo/town1_train_b" "$zoo/town1_f" "$zoo/town1_traffic" "$zoo/town1_fr_s26"
      "$zoo/town1_fr_s27" "$work/policy_cover" "$work/policy_traffic")
arch_sets=(--arch-set branch_dropout=0.1 --arch-set join_dropout=0.1 --arch-set speed_fc_dropout=0.1
           --arch-set image_fc_dropout=0.1)
[ -f "$work/round1/model.onnx" ] || "$bin"/finetune --data "${data[@]}" --init "$model" --rehearse none \
  --batch-size 32 --lr 1e-4 --epochs ${EPOCHS:-2} --patience 2 --loss-weights steer=0.6,gas=0.35,brake=0.05 \
  "${arch_sets[@]}" --val-fraction 0.2 --threads auto --seed 1 --no-progress --out "$work/round1"
echo "round 1: $work/round1/model.onnx (report: $work/round1/report.md)"
