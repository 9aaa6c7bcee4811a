# A tiny MSCP pretraining run for tests and demos on a 2-core CPU: small CNN, narrow heads,
# 32x32 (or 64x64) frames, a few hundred steps. Learns something on a small maze, proves nothing
# about paper-scale results. Keys not given keep the defaults of vision_mscp/config.py.

data:
  path: ""              # dataset directory; give it with --set data.path=DIR
  p_current: 0.2        # value goal = the current state
  p_future: 0.5         # value goal = a future state of the episode (geometric offset)
  p_random: 0.3         # value goal = a random dataset state

network:
  pixel_encoder: impala_small   # IMPALA with 1 residual block a stack (16, 32, 32 channels)
  encoder_proj_dim: 128         # dense layer after the CNN flatten (512 at 32x32)
  channels_last: true           # NHWC layout, ~1.9x faster on these CPUs
  mlp_encoder_dims: []          # state-vector datasets only: raw state into the value/planners
  goal_rep_mlp_dims: [128, 128] # state-vector datasets only: goal representation MLP
  latent_dim: 10                # as the paper: phi in R^10
  value_hidden_dims: [128, 128] # value head MLP (paper: 512 x 3)
  value_num_heads: 2            # value ensemble size
  scp_hidden_dims: [128, 128]   # SCP mean MLP (paper: 512 x 3)
  policy_hidden_dims: [128, 128] # low-level policy MLP (online phase)
  log_std_min: -5.0             # log-std clip
  log_std_max: 2.0

agent:
  discount: 0.99                # gamma
  expectile: 0.7                # tau (Eq. 5)
  beta: 1.0                     # AWR inverse temperature
  awr_max_weight: 100.0         # clip of exp(beta * A)
  slow_horizon: 3               # h of the slow SCP
  target_update_rate: 0.02      # faster Polyak than the paper's 0.005, for short runs
  lr: 1.0e-3                    # larger than the paper's 3e-4, for short runs
  max_consecutive_nonfinite: 5  # stop after this many NaN/Inf steps in a row
  fast_coef: 3.0                # C_f (online phase)
  online_expectile: 0.5         # online value expectile (online phase)
  exploration_temperature: 1.0  # sampling temperature online

train:
  steps: 300                    # a few minutes on 2 cores
  batch_size: 32                # small batches for CPU
  seed: 0                       # network init, sampler and global RNGs
  device: cpu                   # the demo runs on CPU
  amp: false                    # no autocast on CPU anyway
  compile: false                # compiling costs more than it saves on a short run
  log_every: 20                 # metrics every N steps
  checkpoint_every: 100         # checkpoint every N steps
