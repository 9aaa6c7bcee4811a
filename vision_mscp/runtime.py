"""Where and how a run computes: the torch device a ``train.device`` name means, and the global seeds.

torch is imported inside the functions: the config and data layers import this module without it.
"""

from __future__ import annotations

import random
from typing import TYPE_CHECKING

import numpy as np

from vision_mscp.errors import UserError

if TYPE_CHECKING:
    import torch


def is_device_name(name: str) -> bool:
    if name in ("auto", "cpu", "cuda", "mps"):
        return True
    return name.startswith("cuda:") and name[5:].isdigit()


def resolve_device(name: str = "auto") -> torch.device:
    """"auto" -> cuda when available, else cpu; "cpu"; "cuda" / "cuda:N" / "mps" (UserError if unavailable)."""
    import torch

    if not is_device_name(name):
        raise UserError(f"train.device: unknown device {name!r}; use auto, cpu, cuda, cuda:N or mps")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "mps":
        if not torch.backends.mps.is_available():
            raise UserError("train.device: mps requested but no Apple GPU (MPS) is available; use --set train.device=cpu")
        return torch.device("mps")
    if not torch.cuda.is_available():
        raise UserError(f"train.device: {name} requested but no CUDA device is available; use --set train.device=cpu")
    dev = torch.device(name)
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise UserError(f"train.device: {name} requested but only {torch.cuda.device_count()} CUDA device(s) exist")
    return dev


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators (all devices)."""
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - seeds third-party code that uses the legacy global generator
    import torch

    torch.manual_seed(seed)
