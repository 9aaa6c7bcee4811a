# MSCP online phase (Algorithm 2) at CPU scale, on top of a configs/procgen_maze_cpu.yaml pretraining:
#   vision-mscp online --config configs/online_procgen_maze_cpu.yaml --pretrained RUN --out RUN2
#   vision-mscp online ... --set online.method=hiql        (any preset of vision_mscp/agents/presets.py)
# The network, the dataset (data.path) and the other agent keys come from the pretrained run; this
# file only adds the online settings. online_only given --pretrained borrows only its architecture.
# Scale: 3K rounds of 8 workers and 725 gradient steps (none in the warm-up), 9 min with 2 threads, 14 with one;
# the paper's scale is configs/procgen_maze_500.yaml's online section (3M env steps, update ratio 2).

agent:
  lr: 5.0e-4                      # Adam, online fine-tuning (what the README's Table 2 ran; the CPU
                                  # pretraining's 1e-3 is tuned for the value's early learning)
  fast_coef: 3.0                  # C_f (Table 6)
  online_expectile: 0.5           # value expectile on the online half (0.7 stays on the offline half)
  exploration_temperature: 1.0    # std scale of the slow SCP's and the policy's samples (Table 6)

online:
  method: mscp                    # mscp | hiql | mscp_no_Al | mscp_no_slow | mscp_no_scp_tuning | oracle_hiql | online_only
  env_id: vision_mscp/ProcgenMaze-v0
  num_levels: 50                  # training levels = the dataset's (data-tools collect --levels 50)
  start_level: 0
  distribution_mode: small        # the dataset's maze distribution (small: 5..9 cells)
  action_space_kind: procgen15    # the 15 Procgen actions (what data-tools collect records)
  goal_mode: dead_end_far         # goals of the training rollouts; evaluation always uses dead_end_far
  frame_size: 0                   # 0 = the pretrained model's frame size
  max_episode_steps: 100          # time limit (training and evaluation); Procgen's is 500
  num_envs: 8                     # rollout workers (Table 6), one batched NumPy vector env
  env_steps: 24000                # online env steps over all workers (paper: 3M)
  replay_capacity: 40000          # frames (paper: 300K); 64x64 frames: 12 KB each
  update_ratio: 0.25              # gradient steps per round of 8 env steps (paper: 2)
  warmup_steps: 50                # random actions per worker before the policy acts
  batch_size: 32                  # each of the online and the offline batch
  tune_value: true                # V fine-tuning, half online (tau 0.5) / half offline (tau 0.7)
  tune_scps: true                 # SCP fine-tuning (Table 6: true on Procgen; Table 8: needed)
  policy_subgoal: hindsight       # pi_l's training subgoal: phi([s_{t+h} ; s_t]) (Eq. 12), or "planner"
  policy_encoder: value           # pi_l = MLP([enc_v(s) ; w]) on the value's state encoder (stop-gradient): a
                                  # fresh pixel encoder needs far more steps than a CPU run has (paper: own)
  policy_goal_rep_grad: true      # pi_l's gradient also trains phi (HIQL's policy_train_rep on pixels); the value's
                                  # phi alone held too little of the next move's direction for pi_l to learn fast
  eval_every: 8000                # a learning-curve point every N env steps (eval.csv)
  eval_episodes: 50               # per split: training levels and held-out levels
  eval_random_action_prob: 0.05   # the references' 5% random moves
  eval_num_envs: 50               # evaluation episodes side by side
  eval_seed: 0                    # the same evaluation tasks for every method and seed
  log_every: 2000                 # metrics.csv row every N env steps
  checkpoint_every: 8000          # checkpoint (with the replay) every N env steps
  save_replay: true               # exact resume; false = the replay refills after a resume
