# The paper's Table 2 at CPU scale: small Procgen-style mazes (5..9 cells), 50 training levels, 30x30
# frames (2 px a maze tile; the paper's are 64x64); MSCP against passive HIQL, the "w/o Ã^l" and "w/o slow SCP"
# ablations (Table 3), frozen SCPs (Table 8) and online-only RL.
#   vision-mscp experiment configs/experiments/table2_cpu.yaml --seeds 3 --out runs/table2_cpu
# Rerun the same command to resume (finished jobs are skipped, interrupted ones continue from their
# checkpoint). Relative paths here resolve against this file's folder. The report (results.md) puts the
# pretraining's ceilings (eval-pretrain) beside the tables and the paper's ordering with 95% intervals.

name: table2_cpu                  # the experiment's name: the rows of the tables read table2_cpu-TRAIN / -TEST

dataset:                          # collected once and shared by every seed: the passive data is fixed, seeds vary the learners
  # arguments of `data-tools collect` (the runner adds --format dataset --out DIR/data); the command of
  # configs/procgen_maze_cpu.yaml's header. Instead of collect, `path: DIR` names an existing dataset.
  collect: [--env, vision_mscp/ProcgenMaze-v0, --distribution, small, --levels, "50", --episodes, "500",
            --max-steps, "100", --policy, noisy-oracle, --size, "30"]

pretrain:                         # Algorithm 3, once a seed, shared by the methods of that seed
  config: ../procgen_maze_cpu.yaml  # pretraining YAML (relative to this file)
  set: []                         # (train.seed and data.path are the runner's)

online:                           # Algorithm 2, once a method and seed, on that seed's pretraining
  config: ../online_procgen_maze_cpu.yaml  # online YAML (relative to this file)
  # Every method runs Algorithm 2's full update (V, phi and both SCPs fine-tuned, as the paper) for the same
  # 420 s of training time, evaluations not counted: an equal wall-clock budget, not an equal step count. On
  # Table 2's pretrainings this reached more goals than the online file's latent update, which keeps the trunk
  # frozen (docs/benchmarks.md, "Table 8"). Batches of 32 + 32 at one gradient step every 2 rounds of 8 env steps.
  set: [online.update=full, online.max_seconds=420, online.env_steps=1000000, online.update_ratio=0.5,
        online.batch_size=32, online.policy_goal_rep_grad=true]

# the paper's Table 2 (mscp, hiql, online_only), Table 3 (mscp_no_slow, mscp_no_Al) and Table 8 (mscp_no_scp_tuning):
# presets of vision_mscp/agents/presets.py
methods: [mscp, hiql, mscp_no_slow, mscp_no_Al, mscp_no_scp_tuning, online_only]

method_set: {}                    # per-method overrides (none: online_only has no pretrained trunk and runs the full
                                  # update through its preset; it gets the same 420 s as every other method)
