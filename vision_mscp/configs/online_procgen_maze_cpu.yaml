# MSCP online phase at CPU scale, on top of a configs/procgen_maze_cpu.yaml pretraining:
#   vision-mscp online --config configs/online_procgen_maze_cpu.yaml --run RUN --out RUN2
#   vision-mscp online ... --set online.method=hiql        (any preset of vision_mscp/agents/presets.py)
# The network, the dataset (data.path) and the other agent keys come from the pretrained run; this file
# only adds the online settings. online_only (no pretraining) needs --set online.update=full.
#
# CPU deviations from the paper's Algorithm 2 (configs/procgen_maze_500.yaml's online section is the paper's):
# - online.update: latent. V, phi and both SCPs stay at their pretrained values; each finished episode's inputs
#   of Eqs. 11-12 are computed once and a gradient step trains only pi_l and V_f (two MLPs) on those rows, so
#   every transition is replayed hundreds of times instead of about once. The paper fine-tunes V and the SCPs
#   on half online, half offline batches at every step (online.update: full). Given 420 s, 1.7x this phase's time,
#   the full update reached more goals on Table 2's pretrainings (85.3/66.0% against 72.7/56.3%, docs/benchmarks.md,
#   "Table 2 at CPU scale"; configs/experiments/table2_cpu.yaml runs it): add
#   --set online.update=full --set online.max_seconds=420 --set online.env_steps=1000000 --set online.update_ratio=0.5
#   --set online.batch_size=32 --set online.policy_goal_rep_grad=true
# - pi_l sees the value's frozen state features (policy_encoder: value); the paper gives it an encoder of its own.
# - online.greedy_revisit_temperature: 5.0. Evaluation's greedy policy samples pi_l at temperature 5 (the slow SCP's
#   subgoal still its mean) at a frame the episode already stood on; the paper always takes the policy's mode.
# - online.latent_goals: 8. Each transition is cached with 8 goals s_j drawn once, uniformly from its future in its
#   episode (subgoal s_{min(t+h, j)}, r_f toward s_j); the paper draws one such goal afresh at every step.

agent:
  lr: 3.0e-4                      # Adam, pi_l and V_f (Table 6)
  fast_coef: 3.0                  # C_f (Table 6)
  exploration_temperature: 1.0    # std scale of the slow SCP's and the policy's samples when acting (Table 6)

online:
  method: mscp                    # mscp | hiql | mscp_no_Al | mscp_no_slow | mscp_no_scp_tuning | oracle_hiql | online_only
  update: latent                  # frozen trunk, MLP-only steps (see above); "full" is Algorithm 2
  env_id: vision_mscp/ProcgenMaze-v0
  num_levels: 50                  # training levels = the dataset's (data-tools collect --levels 50)
  start_level: 0
  distribution_mode: small        # the dataset's maze distribution (small: 5..9 cells)
  action_space_kind: procgen15    # the 15 Procgen actions (what data-tools collect records)
  random_actions: moving          # warm-up actions and evaluation's random moves: the four directions
  goal_mode: dead_end_far         # goals of the training rollouts; evaluation always uses dead_end_far
  frame_size: 0                   # 0 = the pretrained model's frame size
  max_episode_steps: 100          # time limit (training and evaluation); Procgen's is 500
  num_envs: 8                     # rollout workers (Table 6)
  env_steps: 24000                # online env steps over all workers (paper: 3M)
  warmup_steps: 500               # random actions per worker before the policy acts, as the references
  replay_capacity: 100000         # cached transitions (paper: 300K frames); a row is ~1.2 KB, latent_goals rows a transition
  passive_actions: none           # inverse_dynamics (not in the paper): pi_l also learns from the recordings, each
                                  # transition's action named by a model fit to the online ones. On the demo's data, at
                                  # 8,000 env steps: greedy 42% / 16% against 14% / 20% (docs/benchmarks.md); the demo sets it
  latent_goals: 8                 # goals a cached transition is relabelled with, from its future (0: its episode's last
                                  # frame only). On Table 2's data, 3 seeds: MSCP 55.3%/40.0% against 51.3%/34.3% with 0
                                  # (docs/benchmarks.md); caching costs ~50 s more of a 5-minute run
  update_ratio: 8                 # gradient steps per round of 8 env steps (paper: 2, on 256 frames each). 4 reached the
                                  # same within noise in half the time (greedy 43%/28% against 45%/24%, docs/benchmarks.md)
  batch_size: 256                 # cached rows per step (the references' Procgen batch)
  fast_value_warm_start: true     # V_f starts at the first batch's mean r_f, not at 0
  policy_subgoal: hindsight       # pi_l's training subgoal: phi([s_{t+h} ; s_t]) (Eq. 12)
  policy_encoder: value           # pi_l = MLP([enc_v(s) ; w]) on the value's frozen state encoder
  policy_goal_rep_grad: false     # phi is frozen in the latent mode
  tune_value: true                # online.update=full only: V fine-tuning, online (tau 0.5) / offline (tau 0.7)
  tune_scps: true                 # online.update=full only: SCP fine-tuning (Table 8)
  eval_every: 8000                # a learning-curve point every N env steps (eval.csv)
  eval_episodes: 100              # per split: training levels and held-out levels
  eval_random_action_prob: 0.05   # the references' 5% random moves
  greedy_revisit_temperature: 5.0 # not in the paper: greedy acting samples pi_l where the episode returns to a frame it
                                  # stood on (a deterministic policy would repeat that loop); the paper: always the mode.
                                  # Over 11 runs' training goals: 54.2% at 1, 63.7% at 3, 65.9% at 5 (docs/benchmarks.md)
  eval_num_envs: 50               # evaluation episodes side by side
  eval_seed: 0                    # the same evaluation tasks for every method and seed
  log_every: 2000                 # metrics.csv row every N env steps
  checkpoint_every: 8000          # checkpoint (with both replays) every N env steps
  save_replay: true               # exact resume; false = the replay refills after a resume
