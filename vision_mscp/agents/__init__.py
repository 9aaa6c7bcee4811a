"""vision_mscp.agents."""
