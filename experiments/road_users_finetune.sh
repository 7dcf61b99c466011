#!/usr/bin/env bash
# Issue 31 phase B: the first reacting fine-tunes of the bundled model (models/zoo/cil_sim.onnx) on the expert's
# road-user recordings (sitl collect --stopped-cars 0.45 --pedestrians 0.55 ..., town1 and town4: the
# training towns), then their dev benches on training-side towns only. Report:
# experiments/reports/road_users/report.md.
#
#   RUN=ft2|...|ft6 experiments/road_users_finetune.sh [WORK_DIR]   (default /work/data/road_users; outputs WORK/RUN)
#   RUN=ft3 STAGE=bench experiments/road_users_finetune.sh  only the benches of an existing WORK/RUN
#
# Five runs, each after the one before (RUN=ft2 ... ft6; the report compares them):
# - ft2: the bundled model as it is, 3 epochs on 3,328 frames (window step 7, normal step 15). Its brake
#   output did not move (held-out brake MAE 0.0859 before and after): the bundled model's brake logit is
#   saturated far below 0, so sigmoid passes no gradient.
# - ft3: the same recipe from a copy of the bundled model whose brake rows are reset (w = 0, b = -3:
#   experiments/road_users_brake_init.py), 4 epochs on 4,521 frames (window step 5, normal step 12). A first
#   try at 6 epochs was stopped after its first (10.8 min at load 13, with benches beside it: 6 would not fit).
#   Its brake woke but went the wrong way (0.047 -> 0.005 where the expert stands): L1 trains the conditional
#   median, and the frames whose brake label is 0 outnumber the standing ones (label 0.5) wherever the
#   features do not yet tell them apart.
# - ft4: ft3's model with its brake rows reset again, 3 epochs with --loss mse (the conditional mean: a
#   standing frame's 0.5 error pulls 10x harder than a cruising frame's 0.05), the same frames as ft3.
#   It stops, and then often stays stopped (the inertia problem), in corl2017 too.
# - ft5: ft4's model, 3 more epochs with --loss mse on ft3's frames plus every 2nd frame that pulls away
#   from standstill (--go-step 2: the episode starts and each restart). The gate refused it (LEFT +23% on
#   46 held-out frames); benched all the same.
# - ft6: the whole recipe in one run from the bundled model: brake reset, --loss mse, ft5's frames, 8 epochs,
#   half of every batch rehearsed (--rehearse-ratio 0.5: ft5's corl2017 failures were off-road).
#
# Recipe, and why (the traps of issue 31 item 2):
# - frames: experiments/road_users_select.py: every Nth frame of the encounter windows (2.5 s before the
#   expert slows or stands to 2 s after: approach, braking, standing behind the car / before the person,
#   the pull-away from speed 0) and every Mth outside them; 8 whole runs with a stopped car or a person
#   held out for validation (every 3rd frame; the same 8 runs for every run). The pull-away frames are the answer
#   to the inertia problem (Codevilla 2019): a model whose gas copies its speed input never sees "standing,
#   and now go"; here the image (car gone, person across) separates standing-and-braking from
#   standing-and-going.
# - loss weights steer=0.5,gas=0.3,brake=0.2,speed=0.1 instead of coiltraine's 0.5/0.45/0.05/0.05: with the
#   governor off, the stop must come from the brake output, and standing still needs the speed head below
#   the anti-stall's 0.8 m/s (inference/postprocess.py rule 4c drops the brake and adds gas otherwise).
# - only expert frames (no on-policy data): the speed head never learns the model's own speed.
# - rehearsal: the bundled model's set (models/zoo/cil_sim/rehearsal; ft2 ran with --rehearse auto, which found
#   the same set beside the model), 0.3 of every batch (ft6: 0.5): the new data is
#   the same simulator's expert, so less than the 0.5 default is needed to keep CoRL driving.
# - lr 1e-4 (twice the fine-tuning default): few steps fit the 40-minute budget on the shared 2 cores,
#   always at nice 15.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-/work/data/road_users}
bin=${BIN:-.venv/bin}
stage=${STAGE:-all}
run=${RUN:-ft6}
ft=$work/$run
stamp() { date -u +%H:%M:%S; }
loss=()
ratio=0.3
case $run in
  ft2) sel=$work/sel; init=models/zoo/cil_sim.onnx; epochs=3; steps=(--window-step 7 --normal-step 15) ;;
  ft3) sel=$work/sel3; init=$work/init_brake.onnx; from=models/zoo/cil_sim.onnx; epochs=4
       steps=(--window-step 5 --normal-step 12) ;;
  ft4) sel=$work/sel3; init=$work/init_brake_ft3.onnx; from=$work/ft3/model.onnx; epochs=3
       steps=(--window-step 5 --normal-step 12); loss=(--loss mse) ;;
  ft5) sel=$work/sel5; init=$work/ft4/model.onnx; epochs=3
       steps=(--window-step 5 --normal-step 12 --go-step 2); loss=(--loss mse) ;;
  ft6) sel=$work/sel5; init=$work/init_brake.onnx; from=models/zoo/cil_sim.onnx; epochs=8
       steps=(--window-step 5 --normal-step 12 --go-step 2); loss=(--loss mse); ratio=0.5 ;;
  *) echo "RUN=$run: give ft2, ft3, ft4, ft5 or ft6" >&2; exit 2 ;;
esac

if [ "$stage" = all ]; then
  [ -d "$sel" ] || nice -n 15 "$bin"/python -m experiments.road_users_select \
    "$work/town1_ru" "$work/town4_ru" "${steps[@]}" --out "$sel"
  [ "$init" = models/zoo/cil_sim.onnx ] || [ -f "$init" ] || nice -n 15 "$bin"/python \
    -m experiments.road_users_brake_init "$from" "$init"
  echo "$(stamp) finetune -> $ft"
  /usr/bin/time -v nice -n 15 "$bin"/finetune --data "$sel/train.json" --val-data "$sel/val.json" \
    --init "$init" --rehearse models/zoo/cil_sim/rehearsal --rehearse-ratio "$ratio" --epochs "$epochs" --lr 1e-4 \
    "${loss[@]}" --loss-weights steer=0.5,gas=0.3,brake=0.2,speed=0.1 --threads 2 --no-progress --out "$ft" \
    || echo "$(stamp) finetune exit $? (2: the gate refused it; the candidate is in $ft/rejected)"
  echo "$(stamp) finetune done"
fi

model=$ft/model.onnx
[ -f "$model" ] || model=$ft/rejected/model.onnx  # the gate's refusal is reported, and still benched
bench() {  # NAME ARGS...
  local name=$1; shift
  echo "$(stamp) bench $name"
  /usr/bin/time -f "%e s wall" nice -n 15 "$bin"/sitl bench --model "$model" --jobs 2 --batch 6 \
    --out "$work/bench/$run$name" "$@"
}
ru=(--suite road_users --towns town1,town4 --weathers clear_noon,wet_noon --episodes-per-task 2)
bench _ru "${ru[@]}"
bench _ru_nogov "${ru[@]}" --set governor.enabled=false
bench _corl_town1 --suite corl2017 --towns town1 --weathers clear_noon --episodes-per-task 3
echo "$(stamp) done"
