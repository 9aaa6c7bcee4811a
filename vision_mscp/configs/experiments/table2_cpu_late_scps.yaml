# Table 2 at CPU scale with the SCPs held back to step 1,000 of pretraining (agent.scp_start_step; their
# Adam warm-up then runs from that step) and a slower Adam rate for the fast SCP (agent.fast_scp_lr), MSCP
# against passive HIQL; its dataset and configs are table2_cpu.yaml's, its online phase the online file's latent
# update (table2_cpu.yaml now runs the full update for 420 s):
#   vision-mscp experiment configs/experiments/table2_cpu_late_scps.yaml --seeds 3 --out runs/table2_late_scps
# Compare with the mscp and hiql rows of table2_cpu.yaml on the same seeds and machine
# (docs/benchmarks.md, "Planners held back"). Rerun the same command to resume.

name: table2_cpu_late_scps        # the experiment's name: the rows of the tables read table2_cpu_late_scps-TRAIN / -TEST

dataset:                          # table2_cpu.yaml's: the same arguments of `data-tools collect` give the same data
  collect: [--env, vision_mscp/ProcgenMaze-v0, --distribution, small, --levels, "50", --episodes, "500",
            --max-steps, "100", --policy, noisy-oracle, --size, "30"]

pretrain:                         # Algorithm 3, once a seed, shared by the methods of that seed
  config: ../procgen_maze_cpu.yaml  # pretraining YAML (relative to this file)
  # the SCPs (Eq. 6) from step 1,000, once phi has spread; the fast SCP at 3e-4 where the others learn at 1e-3
  set: [agent.scp_start_step=1000, agent.fast_scp_lr=3e-4]

online:                           # Algorithm 2, once a method and seed, on that seed's pretraining
  config: ../online_procgen_maze_cpu.yaml  # online YAML (relative to this file): the latent update
  set: []                         # extra KEY=VALUE overrides for every method (online.method is the runner's)

methods: [mscp, hiql]             # presets of vision_mscp/agents/presets.py
