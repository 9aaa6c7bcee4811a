# The Table 2 comparison on the state-based PointMaze-Medium (x, y, vx, vy; no pixels): the fast check
# of the algorithm on the CPU. pointmaze_state_large.yaml is the same on PointMaze-Large.
#   vision-mscp experiment configs/experiments/pointmaze_state.yaml --seeds 3 --jobs 2 --out runs/pointmaze_state
# Rerun the same command to resume. Relative paths here resolve against this file's folder.
# The evaluation split is the five fixed tasks (online.eval_goals: tasks), so the tables have one row.

name: pointmaze_state             # the experiment's name: the tables' rows read pointmaze_state-TASKS

dataset:                          # collected once and shared by every seed
  # arguments of `data-tools collect` (the runner adds --format dataset --out DIR/data); the command of
  # configs/pointmaze_state.yaml's header. Or `path: DIR` for an existing dataset.
  collect: [--env, vision_mscp/PointMaze-Medium-v0, --episodes, "100", --policy, navigate]

pretrain:                         # Algorithm 3, once a seed, shared by the methods of that seed
  config: ../pointmaze_state.yaml # pretraining YAML (relative to this file)
  set: []                         # the config's 20,000 steps (train.seed and data.path are the runner's)

online:                           # Algorithm 2, once a method and seed
  config: ../online_pointmaze_state.yaml  # online YAML (relative to this file)
  # a fast check: 48K env steps (6K rounds of 8 workers; at update ratio 8 up to 48K gradient steps of
  # batch 256, from the first finished episode on)
  set: [online.env_steps=48000, online.eval_every=16000, online.checkpoint_every=16000]

methods: [mscp, hiql, online_only]   # presets of vision_mscp/agents/presets.py

method_set:                       # per-method overrides
  # online_only runs the full update (its preset's), each step far dearer than the latent mode's: one a round
  online_only: [online.update_ratio=1.0]
