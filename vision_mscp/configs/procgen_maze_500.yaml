# MSCP pretraining on Procgen maze with 500 training levels, paper scale (paper Table 6,
# Appendix B/C.1; docs/algorithm.md). Data, for example:
#   data-tools collect --env vision_mscp/ProcgenMaze-v0 --levels 500 --episodes 5000 --max-steps 500 \
#     --policy noisy-oracle --format dataset --out data/maze500
# Needs a GPU: about 0.2 gradient steps/s on the 2-core CPU machine at batch 256.
# Every key is optional; omitted keys keep their defaults (vision_mscp/config.py documents each).

data:
  path: ""              # dataset directory; give it with --set data.path=DIR
  p_current: 0.2        # value goal = the current state (reward 0, mask 0)
  p_future: 0.5         # value goal = a future state of the episode, offset ~ Geometric(1 - discount)
  p_random: 0.3         # value goal = a random dataset state

network:
  pixel_encoder: impala         # IMPALA CNN: stacks of 16, 32, 32 channels, 2 residual blocks a stack
  encoder_proj_dim: 512         # dense layer after the CNN flatten (2048 at 64x64) for value-state and planner encoders
  channels_last: true           # NHWC memory layout for the CNNs (same numbers, faster)
  mlp_encoder_dims: []          # state-vector datasets only: value-state/planner encoder MLP (empty = raw state)
  goal_rep_mlp_dims: [512, 512, 512]  # state-vector datasets only: goal representation MLP
  latent_dim: 10                # phi([g ; s]) in R^10, length sqrt(10); the SCPs plan in this latent
  value_hidden_dims: [512, 512, 512]  # LayerNorm MLP of each value head
  value_num_heads: 2            # value ensemble size; the bootstrap takes the min of the target heads
  scp_hidden_dims: [512, 512, 512]    # MLP of each SCP's Gaussian mean
  policy_hidden_dims: [512, 512, 512] # low-level policy MLP (online phase)
  log_std_min: -5.0             # clip of the learned, state-independent log-std
  log_std_max: 2.0

agent:
  discount: 0.99                # gamma
  expectile: 0.7                # tau of the value's expectile loss (Eq. 5)
  beta: 1.0                     # AWR inverse temperature (Eqs. 6 and 12)
  awr_max_weight: 100.0         # clip of exp(beta * A)
  slow_horizon: 3               # h of the slow SCP (Table 6); the fast SCP uses k = 1
  target_update_rate: 0.005     # Polyak rate of the value target network
  lr: 3.0e-4                    # Adam learning rate
  max_consecutive_nonfinite: 5  # stop after this many NaN/Inf steps in a row
  fast_coef: 3.0                # C_f, weight of the fast-SCP advantage (Eq. 12; online phase)
  online_expectile: 0.5         # value expectile on online batches while fine-tuning (online phase)
  exploration_temperature: 1.0  # std scale when sampling subgoals/actions online

train:
  steps: 500000                 # pretraining gradient steps (Appendix C.1)
  batch_size: 256               # the reference code's Procgen batch (Table 6 lists 1024)
  seed: 0                       # network init, sampler and global RNGs
  device: auto                  # cuda if available, else cpu
  amp: true                     # bf16 autocast on GPU (ignored on CPU)
  compile: false                # torch.compile the networks
  log_every: 1000               # metrics every N steps
  checkpoint_every: 50000       # checkpoint every N steps
