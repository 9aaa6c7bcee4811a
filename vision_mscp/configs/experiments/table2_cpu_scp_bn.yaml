# Table 2 at CPU scale with batch statistics in the SCPs' encoders (network.scp_batch_norm, not in the paper),
# MSCP against passive HIQL; the rest is table2_cpu.yaml's (its dataset, configs and online phase):
#   vision-mscp experiment configs/experiments/table2_cpu_scp_bn.yaml --seeds 3 --jobs 2 --out runs/table2_scp_bn
# Compare with the mscp and hiql rows of table2_cpu.yaml on the same seeds and machine
# (docs/benchmarks.md, "Batch statistics in the planners"). Rerun the same command to resume.

name: table2_cpu_scp_bn           # the experiment's name: the rows of the tables read table2_cpu_scp_bn-TRAIN / -TEST

dataset:                          # table2_cpu.yaml's: the same arguments of `data-tools collect` give the same data
  collect: [--env, vision_mscp/ProcgenMaze-v0, --distribution, small, --levels, "50", --episodes, "500",
            --max-steps, "100", --policy, noisy-oracle, --size, "30"]

pretrain:                         # Algorithm 3, once a seed, shared by the methods of that seed
  config: ../procgen_maze_cpu.yaml  # pretraining YAML (relative to this file)
  # Linear -> BatchNorm -> GELU -> LayerNorm in both planners' encoders: no input-independent pattern of their CNNs
  # can outweigh what varies with (g, s), which on seed 0 left the fast SCP predicting one latent everywhere
  set: [network.scp_batch_norm=true]

online:                           # Algorithm 2, once a method and seed, on that seed's pretraining
  config: ../online_procgen_maze_cpu.yaml  # online YAML (relative to this file): the latent update
  set: []                         # extra KEY=VALUE overrides for every method (online.method is the runner's)

methods: [mscp, hiql]             # presets of vision_mscp/agents/presets.py
