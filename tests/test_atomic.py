"""vision_mscp/atomic.py piece by piece: names and modes of what it writes, which temporaries it removes,
the renameat2 exchange and the fallback. Written against the survivors of scripts/mutation.sh atomic;
the fault-at-the-rename checks are in test_wiring.py."""

from __future__ import annotations

import errno
import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from vision_mscp import atomic


def mode(path: Path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


@pytest.fixture
def umask():
    """Set a umask for one test, then restore the one before."""
    before = os.umask(0o022)
    os.umask(before)

    def set_mask(mask: int) -> None:
        os.umask(mask)

    yield set_mask
    os.umask(before)


def dead_pid() -> int:
    """The pid of a process that has ended (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def stale_name(name: str, pid: int, host: str | None = None, tail: str = "abc123") -> str:
    return f".tmp-{name}.{host or atomic._host_tag()}-{pid}.{tail}"


# ----------------------------------------------------------------------------- names


@pytest.mark.parametrize(("hostname", "tag"), [("My-Host.example", "My_Host_example"), ("", "host"),
                                               ("aZ09_", "aZ09_"), ("ü", "_")])
def test_host_tag_keeps_letters_digits_and_underscores_and_replaces_the_rest(monkeypatch, hostname, tag):
    monkeypatch.setattr(atomic.socket, "gethostname", lambda: hostname)
    assert atomic._host_tag() == tag


def test_temporaries_are_hidden_beside_the_target_and_named_after_it_and_this_process(tmp_path):
    prefix = f".tmp-data.{atomic._host_tag()}-{os.getpid()}."
    target = tmp_path / "a" / "b" / "data"  # parents made on the way
    made = atomic.make_temp_dir_beside(target)
    assert made.is_dir() and made.parent == target.parent and made.name.startswith(prefix)
    with atomic.atomic_output_file(tmp_path / "c" / "d" / "model.pt") as tmp:
        assert tmp.parent == tmp_path / "c" / "d" and tmp.name.startswith(".tmp-model.pt.") and tmp.suffix == ".pt"
        tmp.write_bytes(b"x")
    assert (tmp_path / "c" / "d" / "model.pt").read_bytes() == b"x"


def test_writers_make_missing_parents(tmp_path):
    atomic.atomic_write_bytes(tmp_path / "x" / "y" / "z.bin", b"\x00\x01")
    assert (tmp_path / "x" / "y" / "z.bin").read_bytes() == b"\x00\x01"


def test_json_is_indented_by_two_keeps_key_order_and_ends_with_a_newline(tmp_path):
    obj = {"b": 1, "a": [1, 2], "é": "ü"}
    atomic.atomic_write_json(tmp_path / "o.json", obj)
    text = (tmp_path / "o.json").read_text(encoding="utf-8")
    assert text == json.dumps(obj, indent=2) + "\n"
    assert text.index('"b"') < text.index('"a"')
    atomic.atomic_write_text(tmp_path / "t.txt", "naïve ü")
    assert (tmp_path / "t.txt").read_bytes() == "naïve ü".encode()


# ----------------------------------------------------------------------------- modes


@pytest.mark.parametrize(("mask", "file_mode", "dir_mode"), [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700),
                                                              (0o002, 0o664, 0o775)])
def test_files_and_folders_get_the_modes_open_and_mkdir_would_give(tmp_path, umask, mask, file_mode, dir_mode):
    """mkstemp makes 0600 files and mkdtemp 0700 folders; the writers give what the umask allows."""
    umask(mask)
    atomic.atomic_write_bytes(tmp_path / "f", b"1")
    assert mode(tmp_path / "f") == file_mode
    with atomic.atomic_output_file(tmp_path / "g") as tmp:
        tmp.write_bytes(b"2")
    atomic.replace_dir(atomic.make_temp_dir_beside(tmp_path / "d"), tmp_path / "d")  # into place
    old = _folder(tmp_path / "e")
    new_dir = atomic.make_temp_dir_beside(old)
    assert mode(new_dir) == 0o700
    atomic.replace_dir(new_dir, old)  # over the old folder
    assert mode(tmp_path / "d") == dir_mode and mode(tmp_path / "e") == dir_mode
    assert os.umask(mask) == mask  # the umask is left as it was


# ----------------------------------------------------------------------------- stale temporaries


def test_only_the_temporaries_of_ended_processes_of_this_host_for_this_name_are_removed(tmp_path):
    gone = dead_pid()
    keep = {
        stale_name("data", os.getpid()),  # this process: alive
        stale_name("data", gone, host="otherhost"),  # another host: its pids mean nothing here
        stale_name("other", gone),  # another output's
        f".tmp-data.{atomic._host_tag()}-notapid.abc",  # not our pattern
        "data",
    }
    remove = {stale_name("data", gone), stale_name("data", gone, tail="x1.npy")}
    for name in keep | remove:
        (tmp_path / name).write_text("x")
    folder = tmp_path / stale_name("data", gone, tail="dir9")
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "f").write_text("x")
    remove.add(folder.name)
    removed = atomic.remove_stale_temporaries(tmp_path / "data")
    assert sorted(removed) == sorted(tmp_path / n for n in remove)
    assert {p.name for p in tmp_path.iterdir()} == keep


def test_a_stale_link_is_removed_not_what_it_points_to(tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "keep.txt").write_text("mine")
    link = tmp_path / stale_name("data", dead_pid())
    link.symlink_to(elsewhere, target_is_directory=True)
    assert atomic.remove_stale_temporaries(tmp_path / "data") == [link]
    assert not link.is_symlink() and (elsewhere / "keep.txt").read_text() == "mine"


def test_a_temporary_removed_meanwhile_by_another_process_is_no_error(tmp_path, monkeypatch):
    stale = tmp_path / stale_name("data", dead_pid())
    stale.write_text("x")
    real_unlink = Path.unlink

    def racing_unlink(self, *a, **k):  # another writer removes it first
        real_unlink(self, *a, **k)
        raise FileNotFoundError(errno.ENOENT, "gone", str(self))

    monkeypatch.setattr(Path, "unlink", racing_unlink)
    atomic.remove_stale_temporaries(tmp_path / "data")
    assert not stale.exists()
    assert atomic.remove_stale_temporaries(tmp_path / "missing_folder" / "data") == []


def test_pid_alive_asks_with_signal_zero_and_counts_a_foreign_process_as_alive(monkeypatch):
    sent = []
    monkeypatch.setattr(atomic.os, "kill", lambda pid, sig: sent.append((pid, sig)))
    assert atomic._pid_alive(12345) is True and sent == [(12345, 0)]

    def foreign(pid, sig):
        raise PermissionError(errno.EPERM, "not yours")

    monkeypatch.setattr(atomic.os, "kill", foreign)
    assert atomic._pid_alive(1) is True

    def ended(pid, sig):
        raise ProcessLookupError(errno.ESRCH, "no such process")

    monkeypatch.setattr(atomic.os, "kill", ended)
    assert atomic._pid_alive(2) is False


# ----------------------------------------------------------------------------- failures


def test_a_fault_after_the_rename_propagates_as_it_is(tmp_path, monkeypatch):
    """The clean-up of a temporary the rename already moved finds nothing, and the first error stands."""
    real_replace = os.replace

    def replace_then_fail(src, dst):
        real_replace(src, dst)
        raise OSError(errno.EIO, "injected after the rename")

    monkeypatch.setattr(os, "replace", replace_then_fail)
    with pytest.raises(OSError, match="injected after the rename"):
        atomic.atomic_write_bytes(tmp_path / "f", b"new")
    assert (tmp_path / "f").read_bytes() == b"new"


# ----------------------------------------------------------------------------- folders


def _folder(path: Path, tag: str = "old") -> Path:
    path.mkdir()
    (path / "a.txt").write_text(tag)
    return path


def kernel_exchanges(tmp_path: Path) -> bool:
    """Whether renameat2(RENAME_EXCHANGE) works here, asked of libc directly (not through atomic.py)."""
    import ctypes

    a, b = _folder(tmp_path / "probe_a", "a"), _folder(tmp_path / "probe_b", "b")
    try:
        fn = ctypes.CDLL("libc.so.6").renameat2
    except (OSError, AttributeError):
        return False
    ok = fn(-100, os.fsencode(str(a)), -100, os.fsencode(str(b)), 2) == 0  # AT_FDCWD, RENAME_EXCHANGE
    shutil.rmtree(a)
    shutil.rmtree(b)
    return ok


def test_renameat2_exchange_swaps_two_folders_in_one_call(tmp_path, monkeypatch):
    if not kernel_exchanges(tmp_path):
        pytest.skip("this libc, kernel or filesystem has no renameat2 RENAME_EXCHANGE")
    a, b = _folder(tmp_path / "a", "A"), _folder(tmp_path / "b", "B")
    assert atomic._renameat2_exchange(a, b) is True
    assert (a / "a.txt").read_text() == "B" and (b / "a.txt").read_text() == "A"
    monkeypatch.chdir(tmp_path)  # relative paths: resolved against the working directory (AT_FDCWD)
    assert atomic._renameat2_exchange(Path("a"), Path("b")) is True
    assert (a / "a.txt").read_text() == "A" and (b / "a.txt").read_text() == "B"
    assert atomic._renameat2_exchange(a, tmp_path / "missing") is False  # a failed call says so
    assert (a / "a.txt").read_text() == "A"


def test_renameat2_exchange_is_false_without_a_usable_libc(tmp_path, monkeypatch):
    a, b = _folder(tmp_path / "a", "A"), _folder(tmp_path / "b", "B")

    def no_libc(*args, **kwargs):
        raise OSError("no libc here")

    monkeypatch.setattr(atomic.ctypes, "CDLL", no_libc)
    assert atomic._renameat2_exchange(a, b) is False
    assert (a / "a.txt").read_text() == "A"


def test_the_fallback_renames_the_old_folder_aside_beside_it_then_removes_it(tmp_path, monkeypatch):
    target = _folder(tmp_path / "target")
    new_dir = atomic.make_temp_dir_beside(target)
    (new_dir / "a.txt").write_text("new")
    monkeypatch.setattr(atomic, "_renameat2_exchange", lambda a, b: False)
    renames = []
    real_rename = os.rename
    monkeypatch.setattr(os, "rename", lambda a, b: renames.append((Path(a), Path(b))) or real_rename(a, b))
    atomic.replace_dir(new_dir, target)
    (first_src, aside), second = renames
    assert first_src == target and second == (new_dir, target)
    assert aside.parent == target.parent and aside.name.startswith(f".tmp-target.{atomic._host_tag()}-{os.getpid()}.")
    assert (target / "a.txt").read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["target"]


@pytest.mark.parametrize("kind", ["file", "link"])
def test_replace_dir_refuses_a_file_or_a_link_and_leaves_it(tmp_path, kind):
    target = tmp_path / "target"
    if kind == "file":
        target.write_text("a file")
    else:
        _folder(tmp_path / "real", "real")
        target.symlink_to(tmp_path / "real", target_is_directory=True)
    new_dir = atomic.make_temp_dir_beside(target)
    with pytest.raises(NotADirectoryError, match="not a folder; only a folder is replaced") as e:
        atomic.replace_dir(new_dir, target)
    assert e.value.errno == errno.ENOTDIR and e.value.filename == str(target)
    assert e.value.strerror == "not a folder; only a folder is replaced"
    if kind == "file":
        assert target.read_text() == "a file"
    else:
        assert target.is_symlink() and (tmp_path / "real" / "a.txt").read_text() == "real"
    assert new_dir.is_dir()  # the caller's to clean up
    shutil.rmtree(new_dir)
