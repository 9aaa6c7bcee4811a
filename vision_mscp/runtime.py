"""Where and how a run computes: the torch device a ``train.device`` name means, the machine, and the global seeds.

torch is imported inside the functions: the config and data layers import this module without it.
"""

from __future__ import annotations

import functools
import os
import platform
import random
import sys
from importlib import metadata
from pathlib import Path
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


@functools.lru_cache(maxsize=1)
def read_cpuinfo() -> str:
    """The text of ``/proc/cpuinfo`` ("" where there is none: not Linux), read once a process."""
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def cpu_has_native_bf16() -> bool:
    """True where the CPU computes bf16 natively (AVX512-BF16 or AMX), so bf16 autocast is faster."""
    flags = read_cpuinfo()
    return "avx512_bf16" in flags or "amx_bf16" in flags


def cpu_model() -> str:
    """The CPU's model name as the OS reports it (``/proc/cpuinfo``), else what ``platform`` knows."""
    for line in read_cpuinfo().splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and value.strip():
            return value.strip()
    return platform.processor() or platform.machine() or "unknown CPU"


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def machine_summary() -> str:
    """One line naming the machine a run computed on: CPU model, usable cores, native bf16, torch, Python.

    Experiments record it a session, so a table's figures say which machine made them (timings and bf16
    rounding differ between machines)."""
    cores = available_cpus()
    try:
        torch_version = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch_version = "not installed"
    bf16 = "native bf16" if cpu_has_native_bf16() else "no native bf16"
    return (f"{cpu_model()}, {cores} core{'s' if cores != 1 else ''}, {bf16}, torch {torch_version}, "
            f"Python {sys.version.split()[0]}")


def set_cpu_threads(threads: int) -> None:
    """torch's intra-op CPU threads for this process: ``threads`` > 0 sets them (``train.threads``); 0 leaves
    torch's default (one a core, or ``OMP_NUM_THREADS``)."""
    if threads > 0:
        import torch

        torch.set_num_threads(threads)


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators (all devices)."""
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - seeds third-party code that uses the legacy global generator
    import torch

    torch.manual_seed(seed)
