"""vision-mscp: Multiscale State-Centric Planners on pixels, from frame-only recordings."""

import os

# OpenMP threads that spin while waiting make torch ~10x slower whenever another process shares
# these small CPU machines (measured: 0.10 vs 1.06 pretraining steps/s on 2 busy cores). Passive
# waiting costs little on an idle machine. Set before torch loads; an explicit setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
