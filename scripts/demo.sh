#!/usr/bin/env bash
# The whole pipeline at small scale on the CPU, from a fresh machine:
#   record frame-only maze videos -> ingest them into a passive dataset -> look at it ->
#   pretrain MSCP (value + fast and slow SCPs) -> score it with ground truth -> online
#   fine-tuning (Eq. 12) -> evaluate on training and held-out levels -> pictures -> theory.
# Everything lands in demo_out/. Pass --quick for a smoke run of a few minutes (default: about 12 minutes
# after the set-up on 2 CPU cores, docs/benchmarks.md). The demo is small: 10 maze levels, 6,000
# pretraining steps of the CPU recipe (configs/procgen_maze_cpu.yaml) on 30x30 frames and 8,000 online env
# steps of the latent update (configs/online_procgen_maze_cpu.yaml); docs/benchmarks.md has what it reached
# and the results of the 50-level experiment. On 10 levels the recipe's value ranks pairs but walks to few
# goals, so the demo's pretraining adds two settings (docs/algorithm.md, "The frame graph"): the frame
# graph, with random value goals from the state's own component, for the value; and SCPs held back to the
# last 3,000 steps, each step (the recipe's: every 2nd step from the first), so that they fit a value that
# has spread out. The cost is the recipe's: 6,000 value updates and 3,000 SCP updates. The online phase adds
# online.passive_actions=inverse_dynamics (docs/algorithm.md): the recordings have no actions, so a small model
# fit to the online transitions names the move of each recorded one, and the policy learns from those too.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
PY=.venv/bin
OUT=demo_out
STEPS=6000; LEVELS=10; EPISODES=100; ONLINE_STEPS=8000; EVAL=50
if [ "${1:-}" = "--quick" ]; then STEPS=150; LEVELS=5; EPISODES=10; ONLINE_STEPS=1600; EVAL=10; fi
rm -rf "$OUT"; mkdir -p "$OUT"
t0=$(date +%s)

echo; echo "== 1. record: $EPISODES noisy-oracle episodes on $LEVELS small maze levels, 30x30 frames only (mp4)"
$PY/data-tools collect --env vision_mscp/ProcgenMaze-v0 --distribution small --levels "$LEVELS" \
  --episodes "$EPISODES" --max-steps 100 --policy noisy-oracle --format mp4 --size 30 --out "$OUT/recordings"

echo; echo "== 2. ingest the videos into a passive dataset (ground truth goes to a sidecar)"
$PY/data-tools ingest "$OUT/recordings" --out "$OUT/dataset" --size 30 --workers 2
$PY/data-tools check "$OUT/dataset"
$PY/data-tools inspect "$OUT/dataset"
$PY/data-tools preview "$OUT/dataset" --out "$OUT/dataset_preview.png"

echo; echo "== 3. pretrain MSCP on the frames ($STEPS steps of the CPU recipe, configs/procgen_maze_cpu.yaml, with the frame graph; SCPs from step $(( STEPS / 2 )))"
$PY/vision-mscp pretrain --config configs/procgen_maze_cpu.yaml --dataset "$OUT/dataset" --out "$OUT/pretrain" \
  --set train.steps="$STEPS" --set train.log_every=250 --set train.checkpoint_every=1000 \
  --set data.frame_graph=true --set data.random_goals=component \
  --set agent.scp_start_step=$(( STEPS / 2 )) --set agent.scp_update_every=1

echo; echo "== 4. score pretraining with maze ground truth the training never saw"
$PY/vision-mscp eval-pretrain --run "$OUT/pretrain" --test-levels 10 --pairs 1000 --scp-pairs 100 --episodes 20

echo; echo "== 5. online phase (Eq. 11-12): $ONLINE_STEPS env steps in 8 workers, the policy on the frozen pretrained trunk,"
echo "   also learning from the recordings, their actions inferred by an inverse-dynamics model fit online"
$PY/vision-mscp online --config configs/online_procgen_maze_cpu.yaml --run "$OUT/pretrain" \
  --out "$OUT/online" --set online.num_levels="$LEVELS" --set online.env_steps="$ONLINE_STEPS" \
  --set online.warmup_steps=100 --set online.eval_every=0 --set online.eval_episodes="$EVAL" \
  --set online.log_every=2000 --set online.checkpoint_every=4000 --set online.passive_actions=inverse_dynamics -q

echo; echo "== 6. evaluate the policy: $EVAL dead-end goals on training levels and $EVAL on held-out ones"
$PY/vision-mscp evaluate --run "$OUT/online" --episodes "$EVAL" --out "$OUT/online/evaluation.json"

echo; echo "== 7. look at what was learned: the slow/fast SCP chain on a held-out level, and V over the maze"
$PY/vision-mscp viz --run "$OUT/pretrain" --env vision_mscp/ProcgenMaze-v0 --level 1000000 \
  --png "$OUT/rollout.png" --mp4 "$OUT/rollout.mp4" --out "$OUT/rollout.rrd" --max-steps 12
$PY/vision-mscp value-map --run "$OUT/pretrain" --env vision_mscp/ProcgenMaze-v0 --level 1000000 \
  --png "$OUT/value_map.png"
$PY/vision-mscp viz --run "$OUT/online" --env vision_mscp/ProcgenMaze-v0 --level 1000000 \
  --png "$OUT/policy_rollout.png" --max-steps 30

echo; echo "== 8. the paper's theory (Section 3) on small linear MDPs"
$PY/vision-mscp theory --out "$OUT/theory"

echo; echo "== done in $(( $(date +%s) - t0 )) s. Outputs in $OUT/:"
ls "$OUT"
echo "Open rollout.rrd with the rerun viewer (.venv/bin/rerun $OUT/rollout.rrd), or look at the PNGs."
