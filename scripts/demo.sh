#!/usr/bin/env bash
# The whole pipeline that exists today, at small scale on the CPU, from a fresh machine:
#   record frame-only maze videos -> ingest them into a passive dataset -> look at it ->
#   pretrain MSCP (value + fast and slow SCPs) -> score it with ground truth -> pictures.
# Everything lands in demo_out/. Pass --quick for a ~2-minute run (default: ~10 minutes).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
PY=.venv/bin
OUT=demo_out
STEPS=1500; LEVELS=20; EPISODES=60
if [ "${1:-}" = "--quick" ]; then STEPS=150; LEVELS=5; EPISODES=10; fi
rm -rf "$OUT"; mkdir -p "$OUT"
t0=$(date +%s)

echo; echo "== 1. record: $EPISODES noisy-oracle episodes on $LEVELS small maze levels, frames only (mp4)"
$PY/data-tools collect --env vision_mscp/ProcgenMaze-v0 --distribution small --levels "$LEVELS" \
  --episodes "$EPISODES" --max-steps 200 --policy noisy-oracle --format mp4 --out "$OUT/recordings"

echo; echo "== 2. ingest the videos into a passive dataset (ground truth goes to a sidecar)"
$PY/data-tools ingest "$OUT/recordings" --out "$OUT/dataset" --workers 2
$PY/data-tools check "$OUT/dataset"
$PY/data-tools inspect "$OUT/dataset"
$PY/data-tools preview "$OUT/dataset" --out "$OUT/dataset_preview.png"

echo; echo "== 3. pretrain MSCP on the frames ($STEPS steps, configs/tiny_cpu.yaml)"
$PY/vision-mscp pretrain --config configs/tiny_cpu.yaml --dataset "$OUT/dataset" --out "$OUT/pretrain" \
  --set train.steps="$STEPS" --set train.log_every=50 --set train.checkpoint_every=500

echo; echo "== 4. score pretraining with maze ground truth the training never saw"
$PY/vision-mscp eval-pretrain --run "$OUT/pretrain" --test-levels 10 --pairs 1000 --scp-pairs 100

echo; echo "== 5. look at what was learned: the slow/fast SCP chain on a held-out level, and V over the maze"
$PY/vision-mscp viz --run "$OUT/pretrain" --env vision_mscp/ProcgenMaze-v0 --level 1000000 \
  --png "$OUT/rollout.png" --mp4 "$OUT/rollout.mp4" --out "$OUT/rollout.rrd" --max-steps 12
$PY/vision-mscp value-map --run "$OUT/pretrain" --env vision_mscp/ProcgenMaze-v0 --level 1000000 \
  --png "$OUT/value_map.png"

echo; echo "== 6. the paper's theory (Section 3) on small linear MDPs"
$PY/vision-mscp theory --out "$OUT/theory"

echo; echo "== done in $(( $(date +%s) - t0 )) s. Outputs in $OUT/:"
ls "$OUT"
echo "Open rollout.rrd with the rerun viewer (.venv/bin/rerun $OUT/rollout.rrd), or look at the PNGs."
echo "Not in this demo yet: the online phase (Eq. 12) and policy evaluation; they are open issues."
