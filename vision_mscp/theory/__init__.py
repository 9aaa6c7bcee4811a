"""vision_mscp.theory."""
