# The paper's Table 1 comparison on the state-based AntMaze-UMaze at CPU scale (MSCP, HIQL and the online-only
# learner; the paper's online baseline is SAC):
# one seed, each online run capped at 1.5 hours (online.max_seconds in ../online_antmaze_state.yaml; its
# learning-curve evaluations are not counted). With --jobs 3 the three online runs share the cores side by side,
# the same wall-clock budget each (about 1.8 hours in all on 2 cores, docs/benchmarks.md):
#   vision-mscp experiment configs/experiments/antmaze_state.yaml --seeds 1 --jobs 3 --out runs/antmaze_state
# For AntMaze-Medium, point the collect and online.env_id below at vision_mscp/AntMaze-Medium-v0.
# Rerun the same command to resume. Relative paths here resolve against this file's folder.
# The evaluation split is the five fixed tasks (online.eval_goals: tasks), so the tables have one row.

name: antmaze_state              # the experiment's name: the tables' rows read antmaze_state-TASKS

dataset:                          # collected once and shared by every seed
  # arguments of `data-tools collect` (the runner adds --format dataset --out DIR/data); the command of
  # configs/antmaze_state.yaml's header. Or `path: DIR` for an existing dataset.
  collect: [--env, vision_mscp/AntMaze-UMaze-v0, --episodes, "100", --policy, navigate]

pretrain:                         # Algorithm 3, once a seed, shared by the methods of that seed
  config: ../antmaze_state.yaml  # pretraining YAML (relative to this file)
  set: []                         # the config's 20,000 steps (train.seed and data.path are the runner's)

online:                           # Algorithm 2, once a method and seed
  config: ../online_antmaze_state.yaml  # online YAML (relative to this file): up to 1M env steps or 1.5 h
  set: [online.env_id=vision_mscp/AntMaze-UMaze-v0]

methods: [mscp, hiql, online_only]   # presets of vision_mscp/agents/presets.py

method_set: {}                    # per-method overrides, e.g. {online_only: [online.update_ratio=2.0]}
