# MSCP pretraining that finishes in about 40 minutes on one CPU core (no GPU), and still learns the maze:
# small mazes (5..9 cells, --distribution small), 50 training levels, frames of 30x30 px (2 px a tile).
# Data: data-tools collect --env vision_mscp/ProcgenMaze-v0 --distribution small --levels 50
#       --episodes 500 --max-steps 100 --policy noisy-oracle --format dataset --size 30 --out DATA
# (For the paper's 64x64 frames collect without --size and add --set network.frame_crop=40.)
# Keys not given keep the paper-scale defaults of vision_mscp/config.py (configs/procgen_maze_500.yaml).

data:
  p_current: 0.2          # value goal = the current state (docs/algorithm.md)
  p_future: 0.5           # value goal = a future state of the same episode, geometric offset
  p_random: 0.3           # value goal = a random dataset state
  future_offset: truncated_geometric  # not the references': a future goal's geometric offset is drawn inside the
                                  # episode instead of clipped to its last frame (63% of future goals, gamma 0.99, 100 steps)
  augment: none                   # d4 (not the paper's): turn each sample's frames by one of the square's 8 symmetries; on one
                                  # seed it lifted the held-out scores, inside the spread between seeds (docs/benchmarks.md)

network:
  pixel_encoder: impala_small     # IMPALA (16, 32, 32) with 1 residual block a stack: ~2x cheaper
  frame_crop: 18                  # the small mazes fill only the central 18x18 px of a 30x30 frame (40x40 of 64x64; the
                                  # rest is always wall, tests/test_procgen_maze.py): the CNNs see those. 30 px frames with
                                  # this crop run ~4x the steps/s of 64 px ones with crop 40 (docs/benchmarks.md)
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
  slow_horizon: 3                 # h (Table 6, Procgen maze)
  target_update_rate: 0.005       # Polyak rate (as the references)
  lr: 1.0e-3                      # above the paper's 3e-4: the run is 100x shorter. Value-only probes
                                  # (benchmarks/value_probe.py): 1e-3 learned the walls fastest of 5e-4, 1e-3, 2e-3
  lr_warmup_steps: 1000           # not in the paper: the rates rise linearly over the first 1,000 steps. At 1e-3 from step 1,
                                  # phi collapsed to one vector for every (g, s) within a few hundred steps in some seeds
                                  # (goal_rep_std 0.2 -> 0.002), and the value then lost thousands of steps (docs/benchmarks.md)
  scp_update_every: 2             # the SCPs (Eq. 6) on every 2nd step, the value (Eq. 5) on every step: an SCP update
                                  # costs more than a value one. Every 8th step (8,000 steps, no contrast) left the slow SCP's
                                  # ceiling at 20%/8% train/test; this recipe's is 54%/34% (docs/benchmarks.md, Ceilings)
  trajectory_value_bound: true    # not in the paper: V(s, g) >= the recorded path's discounted length (docs/algorithm.md);
                                  # with truncated offsets, test Spearman 0.14 -> 0.45 at step 1,000 (docs/benchmarks.md, Ceilings)
  next_frame_coef: 1.0            # not in the paper: a next-frame contrast on the value's state encoder and phi; without
                                  # it the encoder gave every frame the same features and the policy could not tell where it was
  max_grad_norm: 20.0             # clip each network's gradient norm (usual: 8-15): without it this recipe's value
                                  # blew up at step ~9,400 (loss 1.5 -> 112, phi's spread 0.96 -> 0.29), and with it the
                                  # value learned faster (test Spearman 0.898 against 0.851 at step 9,000). Not in the paper or the references
  fast_coef: 3.0                  # C_f (Table 6; online phase)

train:
  steps: 14000                    # 17-19 minutes at 12-13 steps/s (batch 64, 30x30 frames, 18x18 crop) on one core of an AMD
                                  # EPYC with bf16 beside another job; 39-48 minutes in fp32. 64x64 frames with crop 40 run
                                  # 4.3x slower. Against 7,000 steps, walking up V reached about twice the training goals
                                  # (docs/benchmarks.md, "Table 2 at CPU scale")
  batch_size: 64                  # 64 frames a step: ~4x cheaper than the paper's 256 on 2 cores
  seed: 0
  device: auto                    # cpu here; a GPU if present
  amp: true                       # bf16 autocast on GPU
  cpu_bf16: true                  # bf16 autocast on CPUs with native bf16 (~1.6x); no-op elsewhere
  threads: 1                      # one torch thread: these small convolutions run faster on one than split over two
                                  # (benchmarks/bench_threads.py; docs/benchmarks.md, "Pretraining throughput")
  log_every: 100
  checkpoint_every: 1000
