"""vision_mscp.agents: MSCP's losses (one function per paper equation) and the MSCP agent."""

from vision_mscp.agents.losses import (
    awr_weight,
    expectile_loss,
    fast_scp_reward,
    fast_value_loss,
    policy_awr_loss,
    polyak_update,
    scp_awr_loss,
    value_loss,
)
from vision_mscp.agents.mscp import MSCPAgent, NonFiniteLossError, Planner, TorchBatch

__all__ = [
    "MSCPAgent",
    "NonFiniteLossError",
    "Planner",
    "TorchBatch",
    "awr_weight",
    "expectile_loss",
    "fast_scp_reward",
    "fast_value_loss",
    "policy_awr_loss",
    "polyak_update",
    "scp_awr_loss",
    "value_loss",
]
