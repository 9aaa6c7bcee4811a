# MSCP pretraining on 32x32 pixel PointMaze-Medium frames that finishes in about 26 minutes on
# 2 CPU cores (no GPU): the IMPALA value of configs/procgen_maze_cpu.yaml on the MuJoCo maze's
# frames, with the state PointMaze's goal mixture, horizon, value start and path bound
# (configs/pointmaze_state.yaml). Data: long wandering episodes (1,000 steps each, from one random
# goal to the next), recorded at 32x32 px (a step costs ~4x less than at 64x64), e.g.
#   data-tools collect --env vision_mscp/PointMaze-Medium-v0 --episodes 100 --policy navigate \
#     --format dataset --out data/pointmaze_medium_navigate32 --workers 2 --size 32
# (100,100 frames, 300 MB memory-mapped; 64x64 frames need no flag change here). Score it with
#   vision-mscp eval-pretrain --run RUN --env vision_mscp/PointMaze-Medium-v0
# The same dataset serves configs/pointmaze_state.yaml (its "state" sidecar).
# Keys not given keep the paper-scale defaults of vision_mscp/config.py.

data:
  observations: frames            # learn from the frames (at the size they were recorded), not the state sidecar
  p_current: 0.2                  # value goal = the current state (docs/algorithm.md)
  p_future: 0.5                   # value goal = a future state of the same episode, geometric offset
  p_random: 0.3                   # value goal = a random dataset state
  future_offset: truncated_geometric  # not the references' law: future goals stay inside the episode (the references
                                  # clip the offset to its last frame), as configs/pointmaze_state.yaml

network:
  pixel_encoder: impala_small     # IMPALA (16, 32, 32) with 1 residual block a stack: ~2x cheaper
  frame_crop: 0                   # whole frames: the tracking camera fills the whole view with floor and walls
  encoder_proj_dim: 256           # dense layer after the CNN flatten (paper-scale: 512)
  channels_last: true             # NHWC convolutions, ~1.9x faster on these CPUs
  latent_dim: 10                  # phi in R^10, as the paper
  value_hidden_dims: [256, 256]   # LayerNorm-MLP value heads (paper: 512 x 3)
  value_num_heads: 2              # value ensemble; the bootstrap takes the min of the target heads
  scp_hidden_dims: [256, 256]     # SCP Gaussian-mean MLPs (paper: 512 x 3)
  policy_hidden_dims: [256, 256]  # low-level policy (online phase)

agent:
  discount: 0.99                  # gamma (Table 6)
  expectile: 0.7                  # tau (Table 6)
  beta: 1.0                       # AWR inverse temperature (Table 6)
  slow_horizon: 25                # h = 25 as the paper's state-based mazes (Tables 4-5) and configs/pointmaze_state.yaml:
                                  # the ball crosses a 4-unit cell in ~16 steps, so the Procgen maze's h = 3 is under a cell
  target_update_rate: 0.005       # Polyak rate (as the references)
  lr: 1.0e-3                      # configs/procgen_maze_cpu.yaml's: above the paper's 3e-4, for a run ~100x shorter
  scp_update_every: 4             # the SCPs (Eq. 6) on every 4th step, the value (Eq. 5) on every step: ~1.3x the steps/s of every
                                  # 2nd step, and the value comes out the same (its scores at steps 2,000-5,000 equal to 3 decimals)
  trajectory_value_bound: true    # not in the paper: V(s, g) >= the recorded path's discounted length (docs/algorithm.md);
                                  # the point's dynamics are deterministic, so a recorded path bounds V from below
  next_frame_coef: 0.0            # no next-frame contrast (configs/procgen_maze_cpu.yaml needs one): without its extra
                                  # encoder passes a step runs 1.69x as fast (benchmarks/bench_pretrain_variants.py), and the
                                  # value scores as well at equal steps (0.948 / 0.338 against 0.945 / 0.340 at 9,000; docs/benchmarks.md)
  value_init: -100.0              # not in the paper: V starts at -1 / (1 - gamma), every goal unreachable (the
                                  # references: 0), as configs/pointmaze_state.yaml
  lr_warmup_steps: 1000           # not in the paper: the Adam rates rise linearly over the first 1,000 steps, as
                                  # configs/procgen_maze_cpu.yaml (without it phi can collapse to one vector early on)
  max_grad_norm: 20.0             # clip each network's gradient norm, as configs/procgen_maze_cpu.yaml (its value blew up without)
  fast_coef: 7.0                  # C_f = 7 for the mazes of Tables 4-5 (online phase)

train:
  steps: 10000                    # 26 minutes on 2 idle cores of an AMD EPYC in fp32 (32x32 frames, whole frames, no crop;
                                  # docs/benchmarks.md, "Pixels"). The value then ranks pairs by the geodesic at Spearman 0.947
                                  # and scores 0.33 on the wall-aware score (0.31 at 9,000 steps, 0.26 at 7,000)
  batch_size: 64                  # as configs/procgen_maze_cpu.yaml
  seed: 0
  device: auto                    # cpu here; a GPU if present
  amp: true                       # bf16 autocast on GPU
  cpu_bf16: true                  # bf16 autocast on CPUs with native bf16 (~1.6x); no-op elsewhere
  log_every: 100
  checkpoint_every: 500
