"""Choose MuJoCo's offscreen OpenGL backend (``MUJOCO_GL``) before ``mujoco`` is imported.

MuJoCo's Python bindings read ``MUJOCO_GL`` once, when ``mujoco`` is first imported, so the
choice must be made before that import. :func:`ensure_gl_backend` does it:

1. a ``MUJOCO_GL`` the user has set is respected as is (no probe);
2. otherwise ``egl`` is tried, then ``osmesa``; each candidate is probed in a short subprocess
   that imports ``mujoco`` with that backend and renders one 8x8 frame;
3. the first backend that works is written to ``os.environ`` (with the matching
   ``PYOPENGL_PLATFORM``), so worker processes started later (spawn or forkserver) inherit the
   choice without probing again; if ``mujoco`` was already imported (with MuJoCo's default,
   ``glfw``), its renderer is pointed at the chosen backend, or a warning says how to fix it;
4. when neither works, a one-line :class:`~vision_mscp.errors.UserError` names both failures
   and the Debian packages that provide them.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import warnings
from collections.abc import Callable, Sequence

from vision_mscp.errors import UserError

CANDIDATE_BACKENDS: tuple[str, ...] = ("egl", "osmesa")
DEBIAN_GL_PACKAGES: tuple[str, ...] = ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libosmesa6")
PROBE_TIMEOUT_S = 60.0

_PROBE_SCRIPT = """
import mujoco
model = mujoco.MjModel.from_xml_string(
    '<mujoco><worldbody><light pos="0 0 1"/><geom type="sphere" size=".1"/></worldbody></mujoco>')
data = mujoco.MjData(model)
renderer = mujoco.Renderer(model, 8, 8)
mujoco.mj_forward(model, data)
renderer.update_scene(data)
frame = renderer.render()
renderer.close()
assert frame.shape == (8, 8, 3), frame.shape
print("ok")
"""

_chosen_backend: str | None = None


def probe_backend(backend: str, timeout_s: float = PROBE_TIMEOUT_S) -> str | None:
    """Try to render one tiny frame with ``MUJOCO_GL=backend`` in a subprocess.

    Returns ``None`` when the backend works, else a short description of the failure (the last
    line of the subprocess's error output).
    """
    env = dict(os.environ)
    env["MUJOCO_GL"] = backend
    env["PYOPENGL_PLATFORM"] = backend
    try:
        result = subprocess.run(
            [sys.executable, "-c", _PROBE_SCRIPT],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"{type(err).__name__}: {err}"
    if result.returncode == 0 and "ok" in result.stdout:
        return None
    lines = [line.strip() for line in (result.stderr or result.stdout).splitlines() if line.strip()]
    return lines[-1] if lines else f"exit status {result.returncode}"


def format_backend_failure(failures: dict[str, str]) -> str:
    """One line naming each backend's failure and what to install."""
    tried = "; ".join(f"MUJOCO_GL={name} failed: {why}" for name, why in failures.items())
    return (
        f"MuJoCo offscreen rendering: no OpenGL backend works ({tried}); install the Debian packages "
        f"{' '.join(DEBIAN_GL_PACKAGES)} (apt-get install {' '.join(DEBIAN_GL_PACKAGES)}), "
        "or set MUJOCO_GL to a backend that works here"
    )


def choose_gl_backend(
    candidates: Sequence[str] = CANDIDATE_BACKENDS,
    probe: Callable[[str], str | None] = probe_backend,
) -> str:
    """Return the first backend in ``candidates`` whose probe succeeds; raise UserError if none does."""
    failures: dict[str, str] = {}
    for backend in candidates:
        failure = probe(backend)
        if failure is None:
            return backend
        failures[backend] = failure
    raise UserError(format_backend_failure(failures))


def ensure_gl_backend(probe: Callable[[str], str | None] = probe_backend) -> str:
    """Make sure ``MUJOCO_GL`` names a working backend; return the backend in use.

    A user-set ``MUJOCO_GL`` is respected without probing. The choice is cached per process and
    exported through ``os.environ`` for child processes.
    """
    global _chosen_backend
    user_choice = os.environ.get("MUJOCO_GL", "").strip()
    if user_choice:
        _chosen_backend = user_choice.lower()
        return _chosen_backend
    if _chosen_backend is not None:
        return _chosen_backend
    mujoco_already_imported = "mujoco" in sys.modules
    backend = choose_gl_backend(probe=probe)
    os.environ["MUJOCO_GL"] = backend
    # MuJoCo's egl/osmesa modules refuse a PYOPENGL_PLATFORM that names another platform.
    os.environ["PYOPENGL_PLATFORM"] = backend
    if mujoco_already_imported:
        _repoint_imported_mujoco(backend)
    _chosen_backend = backend
    return backend


def _repoint_imported_mujoco(backend: str) -> None:
    """``mujoco`` was imported (with MuJoCo's default backend) before the choice was made: point
    its renderer's GL context class at ``backend``, or warn when that is not possible."""
    try:
        context_module = importlib.import_module("mujoco.rendering.classic.gl_context")
        backend_module = importlib.import_module(f"mujoco.{backend}")
        context_module.GLContext = backend_module.GLContext
    except Exception as err:  # any failure leaves MuJoCo's own choice in place
        warnings.warn(
            f"mujoco was imported before vision_mscp chose MUJOCO_GL={backend} and its backend could "
            f"not be switched ({type(err).__name__}: {err}); set MUJOCO_GL={backend} before importing mujoco",
            RuntimeWarning,
            stacklevel=3,
        )
