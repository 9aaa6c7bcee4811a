"""Shared fixtures: every test makes its own small synthetic data; nothing is downloaded."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
# the sha256 cache of dataset files (vision_mscp.data.dataset.verified_cache_path): not the user's
os.environ.setdefault("VISION_MSCP_CACHE_DIR", tempfile.mkdtemp(prefix="vision-mscp-test-cache-"))
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op thread for a module: on a busy 2-core machine two OpenMP threads can be many times slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
