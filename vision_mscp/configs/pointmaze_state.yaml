# State-based PointMaze (position and velocity, no pixels): the fast check of the algorithm on
# the CPU, minutes rather than hours. The observations are the "state" sidecar that
# data-tools collect records in the MuJoCo mazes. Data, for example:
#   data-tools collect --env vision_mscp/PointMaze-Medium-v0 --episodes 100 --policy navigate \
#     --format dataset --out data/pointmaze_medium
# (100 wandering episodes of 1,000 steps, as OGBench's navigate datasets).
# Keys not given keep the defaults of vision_mscp/config.py.

data:
  observations: state           # learn from the "state" sidecar (x, y, vx, vy), not the frames
  p_current: 0.2                # value goal = the current state
  p_future: 0.5                 # value goal = a future state, geometric offset
  p_random: 0.3                 # value goal = a random dataset state
  future_offset: truncated_geometric  # future goals stay inside the episode (the references clip to its end)

network:
  mlp_encoder_dims: []          # raw state into the value and planner MLPs (as OGBench's state HIQL)
  goal_rep_mlp_dims: [256, 256] # phi([g ; s]): MLP, then Linear(10), normalised to length sqrt(10)
  latent_dim: 10
  value_state_dims: 2           # not in the paper: V, phi and the SCPs see x, y only; the policy sees the whole state
  value_hidden_dims: [256, 256] # LayerNorm-MLP value heads
  scp_hidden_dims: [256, 256]   # SCP Gaussian-mean MLPs
  policy_hidden_dims: [256, 256]

agent:
  discount: 0.99
  expectile: 0.7
  beta: 1.0
  slow_horizon: 25              # h = 25 as the paper's state-based mazes (Tables 4-5)
  target_update_rate: 0.005
  lr: 3.0e-4
  fast_coef: 7.0                # C_f = 7 for state-based mazes (Tables 4-5)
  trajectory_value_bound: true  # not in the paper: V(s, g) >= the recorded path's discounted length (docs/algorithm.md)
  value_init: -100.0            # not in the paper: V starts at -1 / (1 - gamma), every goal unreachable (the references: 0)

train:
  steps: 20000                  # about 10 minutes on one or two CPU cores
  batch_size: 256
  device: auto
  log_every: 500
  checkpoint_every: 5000
