# MSCP online phase on the state-based AntMaze (8 joint torques from the 29-d state), on top of a
# configs/antmaze_state.yaml pretraining:
#   vision-mscp online --config configs/online_antmaze_state.yaml --run RUN --out RUN2
# The network, the dataset and the other agent keys come from the pretrained run.

agent:
  fast_coef: 7.0                  # C_f = 7 on the state-based mazes (Table 4)
  online_expectile: 0.5
  exploration_temperature: 1.0    # (Table 4)

online:
  method: mscp
  env_id: vision_mscp/AntMaze-UMaze-v0      # the dataset's layout
  max_episode_steps: 0            # 0 = the id's limit (700 steps on UMaze, 1000 on Medium, as D4RL / OGBench)
  num_envs: 8                     # workers (Table 4), one process: MuJoCo state steps are cheap
  vector_env: sync
  env_steps: 1000000              # paper: 3M; online.max_seconds caps the wall-clock time
  max_seconds: 5400               # 1.5 hours a run on 2 CPU cores (0: no cap)
  replay_capacity: 300000         # paper: 300K
  update_ratio: 1.0               # gradient steps per round of 8 env steps (paper: 2)
  warmup_steps: 500               # random actions per worker first (the references': 500)
  batch_size: 256                 # each of the online and the offline batch (paper: 1024)
  tune_value: true                # Table 4: tune value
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
