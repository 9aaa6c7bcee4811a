# table2_cpu.yaml with the pretrained methods on the online file's latent update (V, phi and the SCPs frozen,
# MLP-only steps on cached transitions, 24,000 env steps, about 4 minutes on one core) instead of Algorithm 2's
# full update for 420 s; online-only RL keeps its 420 s of the full update. The same dataset and pretrainings:
#   vision-mscp experiment configs/experiments/table2_cpu_latent.yaml --seeds 3 --out runs/table2_cpu_latent
# (docs/benchmarks.md, "The latent update").
# Rerun the same command to resume (finished jobs are skipped, interrupted ones continue from their
# checkpoint). Relative paths here resolve against this file's folder. The report (results.md) puts the
# pretraining's ceilings (eval-pretrain) beside the tables and the paper's ordering with 95% intervals.

name: table2_cpu_latent           # the experiment's name: the rows of the tables read table2_cpu_latent-TRAIN / -TEST

dataset:                          # collected once and shared by every seed: the passive data is fixed, seeds vary the learners
  # arguments of `data-tools collect` (the runner adds --format dataset --out DIR/data); the command of
  # configs/procgen_maze_cpu.yaml's header. Instead of collect, `path: DIR` names an existing dataset.
  collect: [--env, vision_mscp/ProcgenMaze-v0, --distribution, small, --levels, "50", --episodes, "500",
            --max-steps, "100", --policy, noisy-oracle, --size, "30"]

pretrain:                         # Algorithm 3, once a seed, shared by the methods of that seed
  config: ../procgen_maze_cpu.yaml  # pretraining YAML (relative to this file)
  set: []                         # (train.seed and data.path are the runner's)

online:                           # Algorithm 2, once a method and seed, on that seed's pretraining
  config: ../online_procgen_maze_cpu.yaml  # online YAML (relative to this file): the latent update
  set: []                         # extra KEY=VALUE overrides for every method (online.method is the runner's)

methods: [mscp, hiql, mscp_no_slow, mscp_no_Al, online_only]   # presets of vision_mscp/agents/presets.py

method_set:                       # per-method overrides
  # online-only RL has no pretrained trunk, so it runs Algorithm 2's full update (its preset), and it gets the
  # same wall-clock budget as mscp, not the same step count: far fewer steps fit in that time. Its 420 s are more
  # than mscp's online phase (about 250 s on one core with bf16), so the budget favours it.
  online_only: [online.max_seconds=420, online.env_steps=1000000, online.update_ratio=0.5, online.batch_size=32,
                online.policy_goal_rep_grad=true]
