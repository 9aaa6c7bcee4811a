"""What an install ships and needs: the packaged configs (found by name), the declared dependencies
against the imports, the torch requirement, and the mps device."""

from __future__ import annotations

import ast
import fnmatch
import importlib.resources
import re
import sys
from pathlib import Path

import pytest
import torch
from packaging.requirements import Requirement

from vision_mscp.config import load_config
from vision_mscp.config_files import (
    packaged_config_names,
    packaged_configs_dir,
    read_yaml,
    resolve_config_path,
)
from vision_mscp.errors import UserError
from vision_mscp.experiments import load_experiment
from vision_mscp.runtime import resolve_device
from vision_mscp.training.online import build_online_config

tomllib = pytest.importorskip("tomllib")  # Python 3.11+, to read pyproject.toml

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PACKAGED = ROOT / "vision_mscp" / "configs"


# ----------------------------------------------------------------------------- packaged configs


def test_the_configs_live_in_the_package_and_the_root_configs_links_there():
    assert (ROOT / "configs").is_symlink()
    assert (ROOT / "configs").resolve() == PACKAGED.resolve()
    assert packaged_configs_dir().resolve() == PACKAGED.resolve()
    assert {"tiny_cpu", "procgen_maze_cpu", "online_procgen_maze_cpu"} <= set(packaged_config_names())
    assert {"table2_cpu", "pointmaze_state"} <= set(packaged_config_names("experiment"))


def test_the_package_data_ships_every_config():
    """Every YAML under vision_mscp/configs is a resource of the package and matches the package-data
    patterns that put it into the wheel (pip wheel . then unzip -l lists them)."""
    resources = importlib.resources.files("vision_mscp") / "configs"
    on_disk = sorted(p.relative_to(PACKAGED).as_posix() for p in PACKAGED.rglob("*.yaml"))
    assert len(on_disk) >= 9
    patterns = PYPROJECT["tool"]["setuptools"]["package-data"]["vision_mscp"]
    for rel in on_disk:
        assert (resources / rel).is_file(), rel
        assert any(fnmatch.fnmatch(f"configs/{rel}", pat) and pat.count("/") == f"configs/{rel}".count("/")
                   for pat in patterns), f"{rel} is not in [tool.setuptools.package-data]"


def test_a_name_finds_the_packaged_config(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no configs/ here: only the package has them
    want = load_config(PACKAGED / "procgen_maze_cpu.yaml")
    assert load_config("procgen_maze_cpu") == want
    assert load_config("procgen_maze_cpu.yaml") == want
    assert resolve_config_path("tiny_cpu") == PACKAGED / "tiny_cpu.yaml"
    assert read_yaml("online_procgen_maze_cpu") == read_yaml(PACKAGED / "online_procgen_maze_cpu.yaml")
    assert build_online_config("online_procgen_maze_cpu", None) == build_online_config(
        PACKAGED / "online_procgen_maze_cpu.yaml", None)
    exp = PACKAGED / "experiments" / "table2_cpu.yaml"
    assert resolve_config_path("table2_cpu", "experiment") == exp
    assert resolve_config_path("experiments/table2_cpu") == exp
    assert resolve_config_path("experiments/table2_cpu.yaml", "experiment") == exp
    # what `vision-mscp experiment table2_cpu` needs: load_experiment reads the resolved file, whose
    # relative paths then resolve against the package's folder
    assert load_experiment(resolve_config_path("table2_cpu", "experiment")).pretrain_config == (
        PACKAGED / "procgen_maze_cpu.yaml").resolve()
    # a config and an experiment may share a name: each kind looks in its own folder
    assert resolve_config_path("pointmaze_state") == PACKAGED / "pointmaze_state.yaml"
    assert resolve_config_path("pointmaze_state", "experiment") == PACKAGED / "experiments/pointmaze_state.yaml"


def test_a_path_still_works_and_a_local_file_wins_over_a_packaged_name(tmp_path, monkeypatch):
    assert load_config(ROOT / "configs/tiny_cpu.yaml") == load_config(PACKAGED / "tiny_cpu.yaml")
    monkeypatch.chdir(tmp_path)
    Path("tiny_cpu.yaml").write_text("train:\n  steps: 7\n")
    assert resolve_config_path("tiny_cpu.yaml") == Path("tiny_cpu.yaml")
    assert load_config("tiny_cpu.yaml").train.steps == 7
    assert load_config("tiny_cpu").train.steps != 7  # no such file: the packaged one
    with pytest.raises(UserError, match="file not found"):  # a path is never looked up by name
        load_config(tmp_path / "sub" / "procgen_maze_cpu.yaml")


def test_the_clone_paths_of_the_experiments_still_resolve():
    for path in (ROOT / "configs/experiments/table2_cpu.yaml", PACKAGED / "experiments/table2_cpu.yaml"):
        exp = load_experiment(path)
        assert exp.pretrain_config == (PACKAGED / "procgen_maze_cpu.yaml").resolve()
        assert exp.online_config == (PACKAGED / "online_procgen_maze_cpu.yaml").resolve()


def test_an_unknown_name_is_one_line_listing_the_packaged_names(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UserError) as e:
        load_config("procgen_maze_gpu")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("procgen_maze_gpu: no such config file")
    for name in packaged_config_names():
        assert name in msg
    with pytest.raises(UserError, match=r"^table3: no such experiment file, nor a packaged experiment.*table2_cpu"):
        resolve_config_path("table3", "experiment")


# ----------------------------------------------------------------------------- dependencies

# import name -> distribution, where they differ
IMPORT_TO_DIST = {
    "cv2": "opencv-python-headless",
    "yaml": "pyyaml",
    "PIL": "pillow",
    "av": "av",
    "mujoco": "mujoco",
    "rerun": "rerun-sdk",
    "rerun_cli": "rerun-sdk",  # the viewer binary of rerun-sdk
    "mpl_toolkits": "matplotlib",
    "sklearn": "scikit-learn",
}
# imported modules that need a distribution they do not name
INDIRECT = {"torch.utils.tensorboard": "tensorboard"}
FIRST_PARTY = {"vision_mscp", "data_tools"}


def _dist(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _imported_distributions() -> dict[str, set[str]]:
    """distribution -> the files that import it, from every import (top level and in functions)."""
    used: dict[str, set[str]] = {}
    for pkg in sorted(FIRST_PARTY):
        for f in sorted((ROOT / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(f.read_text(), str(f))):
                if isinstance(node, ast.Import):
                    modules = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    modules = [node.module]
                else:
                    continue
                for module in modules:
                    top = module.split(".")[0]
                    dists = [INDIRECT[m] for m in INDIRECT if module == m or module.startswith(m + ".")]
                    if top not in sys.stdlib_module_names and top not in FIRST_PARTY:
                        dists.append(IMPORT_TO_DIST.get(top, top))
                    for d in dists:
                        used.setdefault(_dist(d), set()).add(f.relative_to(ROOT).as_posix())
    return used


def test_the_declared_dependencies_are_the_imported_ones():
    declared = {_dist(Requirement(r).name) for r in PYPROJECT["project"]["dependencies"]}
    used = _imported_distributions()
    undeclared = {d: sorted(used[d]) for d in sorted(set(used) - declared)}
    unused = sorted(declared - set(used))
    assert not undeclared, f"imported but not in [project.dependencies] (or map the import name in IMPORT_TO_DIST): {undeclared}"
    assert not unused, f"declared in [project.dependencies] but never imported by vision_mscp/ or data_tools/: {unused}"


def test_the_torch_requirement_accepts_the_tested_and_newer_versions():
    (torch_req,) = [Requirement(r) for r in PYPROJECT["project"]["dependencies"] if Requirement(r).name == "torch"]
    for version in ("2.4.0", "2.13.0", "2.15.0", "2.20.1"):
        assert torch_req.specifier.contains(version), version
    assert not torch_req.specifier.contains("2.3.1")
    assert torch_req.specifier.contains(torch.__version__.split("+")[0])


# ----------------------------------------------------------------------------- devices


def test_mps_is_a_valid_device_and_resolves_only_where_there_is_one(monkeypatch):
    cfg = load_config(None, ["train.device=mps"])
    assert cfg.train.device == "mps"
    with pytest.raises(UserError, match="train.device must be auto, cpu, cuda, cuda:N or mps"):
        load_config(None, ["train.device=metal"])
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)  # as on this machine
    with pytest.raises(UserError) as e:
        resolve_device("mps")
    assert "\n" not in str(e.value) and "no Apple GPU (MPS)" in str(e.value) and "train.device=cpu" in str(e.value)
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: True)
    assert resolve_device("mps") == torch.device("mps")


def test_this_machine_has_no_mps_and_says_so():
    if torch.backends.mps.is_available():
        pytest.skip("an Apple GPU is here")
    with pytest.raises(UserError, match="mps requested but no Apple GPU"):
        resolve_device("mps")


def test_an_experiment_is_found_by_its_packaged_name_from_any_folder(tmp_path, monkeypatch):
    from vision_mscp.experiments import load_experiment

    monkeypatch.chdir(tmp_path)
    exp = load_experiment("table2_cpu")
    assert exp.name == "table2_cpu" and exp.pretrain_config.name == "procgen_maze_cpu.yaml"
