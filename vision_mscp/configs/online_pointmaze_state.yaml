# MSCP online phase on the state-based PointMaze (x, y, vx, vy): the fast check of the algorithm,
# on top of a configs/pointmaze_state.yaml pretraining:
#   vision-mscp online --config configs/online_pointmaze_state.yaml --run RUN --out RUN2
# The network, the dataset and the other agent keys come from the pretrained run.

agent:
  fast_coef: 7.0                  # C_f = 7 on the state-based mazes (Table 4)
  online_expectile: 0.5
  exploration_temperature: 1.0    # (Table 4)

online:
  method: mscp
  env_id: vision_mscp/PointMaze-Medium-v0   # the dataset's layout
  max_episode_steps: 0            # 0 = the id's limit (1000 steps on Medium, as D4RL / OGBench)
  num_envs: 8                     # workers (Table 4), one process: MuJoCo state steps are cheap
  vector_env: sync
  env_steps: 200000               # paper: 3M
  replay_capacity: 200000         # paper: 300K
  update: latent                  # not the paper's: V, phi and the SCPs stay frozen, each finished episode's
                                  # inputs of Eqs. 11-12 are cached once, and a gradient step trains pi_l and V_f
                                  # only, two small MLPs (online_only runs the full update, its preset's: give it
                                  # --set online.update_ratio=1, as the experiments do)
  latent_goals: 8                 # each cached transition with 8 goals drawn from its future (the paper: one, drawn
                                  # afresh at every step). Medium, 3 seeds: MSCP 63.3% greedy against 53.3% with 0
                                  # (docs/benchmarks.md)
  update_ratio: 8.0               # gradient steps per round of 8 env steps (paper: 2): cheap steps, so many
  policy_encoder: own             # pi_l's own MLP over the whole state (x, y, vx, vy); V sees x, y only
  warmup_steps: 100               # random actions per worker first
  batch_size: 256                 # rows a step (full update: each of the online and offline batches; paper: 1024)
  tune_value: false               # frozen by update: latent (Table 4 tunes V, on the full update)
  tune_scps: false                # Table 4: the SCPs stay frozen on the state-based mazes
  policy_subgoal: hindsight
  policy_goal_rep_grad: false     # true: pi_l's gradient also trains phi (HIQL's policy_train_rep on pixels)
  eval_every: 20000
  eval_episodes: 50               # the fixed tasks 1..5, 10 episodes each
  eval_random_action_prob: 0.05
  eval_num_envs: 50
  eval_goals: tasks
  eval_seed: 0
  log_every: 5000
  checkpoint_every: 50000
  save_replay: true
