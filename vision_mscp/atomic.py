"""Atomic file and directory writes: write to a temporary path in the same folder, then rename.

A reader never sees a half-written file, and a process killed mid-write leaves the previous
version in place, plus, at worst, a hidden temporary. Each temporary's name carries the host and
process that made it (``.tmp-NAME.HOST-PID.RANDOM``), and the next write of ``NAME`` in the same
folder removes those whose process has ended (:func:`remove_stale_temporaries`).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import json
import os
import re
import shutil
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

_TMP_PREFIX = ".tmp-"


def _host_tag() -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname()) or "host"


def _temp_prefix(name: str) -> str:
    """Prefix of this process's temporaries for ``name``: ``.tmp-NAME.HOST-PID.``."""
    return f"{_TMP_PREFIX}{name}.{_host_tag()}-{os.getpid()}."


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    return True


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the temporaries for ``path`` left in its folder by processes of this host that ended.

    Returns what was removed. Temporaries of live processes (this one included) and of other
    hosts (a shared filesystem) are left alone.
    """
    path = Path(path)
    pattern = re.compile(rf"^{re.escape(_TMP_PREFIX + path.name)}\.(?P<host>[A-Za-z0-9_]+)-(?P<pid>\d+)\.[A-Za-z0-9_]+(\.[A-Za-z0-9_]+)?$")
    removed = []
    host = _host_tag()
    try:
        entries = list(os.scandir(path.parent))
    except FileNotFoundError:
        return removed
    for entry in entries:
        m = pattern.match(entry.name)
        if not m or m["host"] != host or _pid_alive(int(m["pid"])):
            continue
        target = Path(entry.path)
        with contextlib.suppress(FileNotFoundError):
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(target)
            else:
                target.unlink()
            removed.append(target)
    return removed


def _default_mode(directory: bool = False) -> int:
    """The mode a plain open()/mkdir() would give under the current umask (mkstemp gives 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    return (0o777 if directory else 0o666) & ~umask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (fsync, then rename over the old file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path.name), dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


@contextlib.contextmanager
def atomic_output_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    For writers that need a filename (``np.savez``, ``cv2.VideoWriter``, ``torch.save``).
    On any exception the temporary is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = path.parent / f"{_temp_prefix(path.name)}{os.urandom(4).hex()}{path.suffix}"  # keeps the suffix writers look at
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def make_temp_dir_beside(path: str | os.PathLike) -> Path:
    """A fresh hidden directory in the same parent as ``path`` (same filesystem, so renames are atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    return Path(tempfile.mkdtemp(prefix=_temp_prefix(path.name), dir=path.parent))


_RENAME_EXCHANGE = 2


def _renameat2_exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths with Linux renameat2(RENAME_EXCHANGE). False where unsupported."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    res = fn(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), _RENAME_EXCHANGE)
    return res == 0


def replace_dir(new_dir: str | os.PathLike, target: str | os.PathLike) -> None:
    """Move the finished directory ``new_dir`` to ``target``, replacing any existing ``target``.

    Where the kernel supports it the swap is a single atomic exchange; otherwise the old
    directory is first renamed aside, then the new one into place, then the old one removed.
    A ``target`` that is a file or a symbolic link is refused with :class:`NotADirectoryError` and
    left as it is: only a folder is ever replaced. Callers decide beforehand that the folder is
    theirs to replace.
    """
    new_dir, target = Path(new_dir), Path(target)
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise NotADirectoryError(errno.ENOTDIR, "not a folder; only a folder is replaced", str(target))
    os.chmod(new_dir, _default_mode(directory=True))  # mkdtemp makes 0700 folders; give the final one normal ones
    if not target.exists():
        os.rename(new_dir, target)
        return
    if _renameat2_exchange(new_dir, target):
        shutil.rmtree(new_dir)  # new_dir now holds the old contents
        return
    aside = Path(tempfile.mkdtemp(prefix=_temp_prefix(target.name), dir=target.parent))
    os.rmdir(aside)
    os.rename(target, aside)
    os.rename(new_dir, target)
    shutil.rmtree(aside)
