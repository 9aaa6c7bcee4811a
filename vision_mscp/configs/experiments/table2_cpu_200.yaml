# Table 2 at CPU scale on the same 50,500 frames spread over 200 levels instead of 50, with the value
# recipe that walks up best on this machine (not the paper's; docs/benchmarks.md, "More steps, or the graph's
# target, on 200 levels"): every sample turned by a symmetry of the square, the frame graph's bound with half
# the random goals from the state's component, the SCPs from step 3,000, and 28,000 pretraining steps.
#   vision-mscp experiment configs/experiments/table2_cpu_200.yaml --seeds 3 --jobs 2 --out runs/table2_cpu_200
# About 39 min a pretraining and 7.5 min an online run with two jobs on 2 cores: about 2.1 h for 3 seeds.
# Rerun the same command to resume. Relative paths here resolve against this file's folder.

name: table2_cpu_200              # the rows of the tables read table2_cpu_200-TRAIN / -TEST

dataset:                          # Table 2's collection command with --levels 200 (2 or 3 episodes a level)
  collect: [--env, vision_mscp/ProcgenMaze-v0, --distribution, small, --levels, "200", --episodes, "500",
            --max-steps, "100", --policy, noisy-oracle, --size, "30"]

pretrain:                         # Algorithm 3, once a seed
  config: ../procgen_maze_cpu.yaml
  set: [data.augment=d4,                 # one of the square's 8 symmetries a sample (not in the paper)
        data.frame_graph=true,           # equal frames are one state: the recorded-path bound across episodes
        data.random_goals=component,     # random value goals from the state's component of the graph ...
        data.component_goal_share=0.5,   # ... for half of them, the rest from any frame (phi spreads sooner)
        agent.scp_start_step=3000,       # the SCPs learn once phi has spread
        train.steps=28000]               # twice the recipe's 14,000

online:                           # Algorithm 2: Table 2's full update for 420 s, on the dataset's 200 levels
  config: ../online_procgen_maze_cpu.yaml
  set: [online.update=full, online.max_seconds=420, online.env_steps=1000000, online.update_ratio=0.5,
        online.batch_size=32, online.policy_goal_rep_grad=true, online.num_levels=200]

methods: [mscp, hiql, mscp_no_slow, mscp_no_Al, mscp_no_scp_tuning, online_only]

method_set: {}                    # online_only has no pretraining; it gets the same 420 s
