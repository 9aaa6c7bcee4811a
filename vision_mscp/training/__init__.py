"""vision_mscp.training."""
