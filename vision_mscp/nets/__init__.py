"""vision_mscp.nets."""
