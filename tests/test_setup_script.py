"""scripts/setup.sh's decisions, without a network: its functions run in bash with fake tools on PATH."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SETUP = ROOT / "scripts" / "setup.sh"
BASH = shutil.which("bash")

pytestmark = pytest.mark.skipif(BASH is None, reason="no bash")


def fake_bin(tmp_path: Path, tools: dict[str, str]) -> Path:
    """A folder of executables, each a shell script: every call is logged to calls.log."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "calls.log"
    for name, body in tools.items():
        p = bin_dir / name
        p.write_text(f"#!{BASH}\necho \"{name} $*\" >> {log}\n{body}\n")
        p.chmod(0o755)
    return bin_dir


def run(snippet: str, path: Path, **env: str) -> subprocess.CompletedProcess:
    """Source setup.sh (which then runs nothing) and run ``snippet`` with PATH = ``path`` only."""
    full_env = {"PATH": str(path), "HOME": os.environ.get("HOME", "/tmp"), **env}
    return subprocess.run([BASH, "-c", f'source "{SETUP}"; {snippet}'], env=full_env, capture_output=True,
                          text=True, timeout=30)


def calls(tmp_path: Path) -> str:
    log = tmp_path / "calls.log"
    return log.read_text() if log.exists() else ""


def test_the_script_parses():
    assert subprocess.run([BASH, "-n", str(SETUP)]).returncode == 0


def test_without_apt_get_the_debian_step_is_skipped_in_one_line(tmp_path):
    bin_dir = fake_bin(tmp_path, {"id": "echo 0", "dpkg": "exit 1"})
    r = run("install_debian_packages; echo rc=$?", bin_dir)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[-1] == "rc=0" and len(lines) == 2 and "no apt-get here: skipping the Debian packages" in lines[0]
    assert "dpkg" not in calls(tmp_path)


def test_not_root_and_no_sudo_skips_the_debian_step(tmp_path):
    bin_dir = fake_bin(tmp_path, {"id": "echo 1000", "dpkg": "exit 1", "apt-get": "exit 0"})
    r = run("install_debian_packages; echo rc=$?", bin_dir)
    assert r.returncode == 0, r.stderr
    assert "not root and no sudo: skipping the Debian packages libegl1" in r.stdout and "rc=0" in r.stdout
    assert "apt-get" not in calls(tmp_path)


def test_as_root_the_missing_packages_are_installed_and_present_ones_skipped(tmp_path):
    # libegl1 is installed, the rest are not
    bin_dir = fake_bin(tmp_path, {"id": "echo 0", "dpkg": '[ "$2" = libegl1 ]', "apt-get": "exit 0"})
    r = run("install_debian_packages", bin_dir)
    assert r.returncode == 0, r.stderr
    assert "installing Debian packages: libegl-mesa0 libgl1-mesa-dri libosmesa6" in r.stdout
    log = calls(tmp_path)
    assert "apt-get update -qq" in log and "apt-get install -y -qq libegl-mesa0 libgl1-mesa-dri libosmesa6" in log
    assert "sudo" not in log


def test_a_user_with_sudo_installs_through_it_and_nothing_runs_when_all_are_there(tmp_path):
    bin_dir = fake_bin(tmp_path, {"id": "echo 1000", "dpkg": "exit 1", "apt-get": "exit 0", "sudo": '"$@"'})
    assert run("install_debian_packages", bin_dir).returncode == 0
    assert "sudo apt-get install -y -qq libegl1" in calls(tmp_path)
    (tmp_path / "calls.log").unlink()
    (bin_dir / "dpkg").write_text(f"#!{BASH}\nexit 0\n")
    r = run("install_debian_packages", bin_dir)
    assert r.returncode == 0 and r.stdout == "" and "apt-get" not in calls(tmp_path)


def test_torch_comes_from_the_index_given_else_the_tested_cpu_version(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run("torch_pip_args", empty).stdout.strip() == "torch==2.13.0"
    url = "https://download.pytorch.org/whl/cu124"
    assert run("torch_pip_args", empty, TORCH_INDEX_URL=url).stdout.strip() == f"torch --index-url {url}"
    assert run("torch_pip_args", empty, TORCH_INDEX_URL=url, TORCH_VERSION="2.13.0").stdout.strip() == (
        f"torch==2.13.0 --index-url {url}")


def test_a_python_with_torch_gets_a_venv_that_keeps_it(tmp_path):
    with_torch = tmp_path / "py_with_torch"
    with_torch.write_text(f"#!{BASH}\necho 2.15.0+cu124\n")
    without = tmp_path / "py_without"
    without.write_text(f"#!{BASH}\nexit 1\n")
    for p in (with_torch, without):
        p.chmod(0o755)
    empty = tmp_path / "empty"
    empty.mkdir()
    r = run(f'torch_version "{with_torch}"; venv_flags "{with_torch}"; venv_flags "{without}"; '
            f'torch_version "{without}" || echo none', empty)
    assert r.stdout.splitlines() == ["2.15.0+cu124", "--system-site-packages", "none"], r.stderr
