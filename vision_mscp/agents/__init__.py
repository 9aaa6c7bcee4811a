"""vision_mscp.agents: MSCP's losses (one function per paper equation) and the MSCP agent.

The names below load on first use, so that ``vision_mscp.agents.presets`` (the method table, which the command
line's ``--help`` reads) imports without torch.
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> the submodule that defines it
_LAZY: dict[str, str] = {
    "awr_weight": "losses",
    "expectile_loss": "losses",
    "fast_scp_reward": "losses",
    "fast_value_loss": "losses",
    "policy_awr_loss": "losses",
    "polyak_update": "losses",
    "scp_awr_loss": "losses",
    "value_loss": "losses",
    "MSCPAgent": "mscp",
    "NonFiniteLossError": "mscp",
    "Planner": "mscp",
    "TorchBatch": "mscp",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:  # AttributeError lets ``from vision_mscp.agents import online`` import the submodule
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
