"""vision_mscp.viz."""
