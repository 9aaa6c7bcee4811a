"""vision-mscp: Multiscale State-Centric Planners on pixels, from frame-only recordings."""

__version__ = "0.1.0"
