"""Maze steps/s: our NumPy maze (single env and batched) side by side with the C++ Procgen maze.

    .venv/bin/python benchmarks/bench_maze.py [--seconds 3] [--repeats 2] [--num-envs 64]
                                              [--distribution-mode easy] [--skip-procgen]

Measures, with uniformly random actions over the 15 Procgen actions and autoreset included:
  * ours, single env through ``gym.make("vision_mscp/ProcgenMaze-v0")`` (and the bare class);
  * ours, ``ProcgenMazeVectorEnv`` with --num-envs envs (frames of all envs in one array);
  * the baseline, Procgen's C++ maze from the ``procgen2`` wheel: one env through old gym's
    ``gym.make("procgen:procgen-maze-v0")`` and through gym3 ``ProcgenGym3Env(num=1)``, and
    ``ProcgenGym3Env(num=--num-envs)``. procgen2 needs numpy<2 and gym3, so it runs in its own
    virtual environment, built once under --venv (``python3.11 -m venv``, then
    ``pip install procgen2 "numpy<2"``). If that fails the script says why and still prints ours.
Both sides use the same distribution mode and unlimited levels (num_levels=0). Each figure is the
best of --repeats runs of --seconds each, the two sides interleaved, because the machine's cores
may be shared. Targets: single env >= 0.5x Procgen's single env (the faster of its two
single-env interfaces), batched >= 1.0x Procgen with the same number of envs.
Results are also written to --out (JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import vision_mscp.envs  # noqa: F401  (registers the ids)
from vision_mscp.atomic import atomic_write_json
from vision_mscp.envs import PROCGEN_MAZE_ID
from vision_mscp.envs.procgen_maze import ProcgenMazeEnv
from vision_mscp.envs.procgen_vector import ProcgenMazeVectorEnv

PROCGEN_SCRIPT = textwrap.dedent(
    """
    import json, sys, time, warnings
    warnings.filterwarnings("ignore")
    import numpy as np
    which, seconds, num, mode = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    rng = np.random.default_rng(0)
    if which == "gym":
        import gym
        env = gym.make("procgen:procgen-maze-v0", distribution_mode=mode, num_levels=0, start_level=0)
        env.reset()
        acts = rng.integers(0, 15, size=1 << 20).tolist()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(1000):
                out = env.step(acts[n & ((1 << 20) - 1)])
                n += 1
                if out[2] or (len(out) == 5 and out[3]):
                    env.reset()
        rate = n / (time.perf_counter() - t0)
    else:
        from procgen import ProcgenGym3Env
        env = ProcgenGym3Env(num=num, env_name="maze", distribution_mode=mode, num_levels=0, start_level=0)
        acts = rng.integers(0, 15, size=(1024, num)).astype(np.int32)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for k in range(100):
                env.act(acts[(n + k) & 1023])
                rew, obs, first = env.observe()
                frames = obs["rgb"]
            n += 100
        rate = n * num / (time.perf_counter() - t0)
        assert frames.shape == (num, 64, 64, 3)
    print(json.dumps({"steps_per_s": rate}))
    """
)


def build_procgen_venv(venv: Path) -> tuple[Path | None, str]:
    """Create (once) a venv holding procgen2 and numpy<2; returns (its python or None, a note)."""
    python = venv / "bin" / "python"
    if python.exists():
        probe = subprocess.run([str(python), "-c", "import procgen, gym3"], capture_output=True, text=True)
        if probe.returncode == 0:
            return python, f"reused {venv}"
    base = shutil.which("python3.11") or shutil.which("python3")
    if base is None:
        return None, "no python3.11 or python3 on PATH to build the procgen2 venv"
    log = venv.parent / "procgen-venv-build.log"
    venv.parent.mkdir(parents=True, exist_ok=True)
    print(f"building the procgen2 venv in {venv} (log: {log}) ...", flush=True)
    with open(log, "w") as fh:
        # The project venv's own variables must not leak into the other interpreter.
        env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
        steps = (
            [base, "-m", "venv", "--clear", str(venv)],
            [str(python), "-m", "pip", "install", "-q", "procgen2", "numpy<2"],
        )
        for cmd in steps:
            rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env).returncode
            if rc != 0:
                tail = log.read_text().strip().splitlines()[-3:]
                return None, f"`{' '.join(cmd)}` failed (rc={rc}): {' | '.join(tail)}"
    probe = subprocess.run([str(python), "-c", "import procgen, gym3"], capture_output=True, text=True)
    if probe.returncode != 0:
        return None, f"procgen does not import in {venv}: {probe.stderr.strip().splitlines()[-1:]}"
    return python, f"built {venv}"


def procgen_rate(python: Path, which: str, seconds: float, num: int, mode: str) -> float | None:
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    proc = subprocess.run(
        [str(python), "-c", PROCGEN_SCRIPT, which, str(seconds), str(num), mode],
        capture_output=True,
        text=True,
        env=env,
        timeout=seconds * 20 + 120,
    )
    if proc.returncode != 0:
        print(f"procgen {which} (num={num}) failed: {proc.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
        return None
    return float(json.loads(proc.stdout.strip().splitlines()[-1])["steps_per_s"])


def single_env_rate(env: gym.Env, seconds: float) -> float:
    env.reset(seed=0)
    acts = np.random.default_rng(0).integers(0, 15, size=1 << 20).tolist()
    mask = (1 << 20) - 1
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(1000):
            _, _, term, trunc, _ = env.step(acts[n & mask])
            n += 1
            if term or trunc:
                env.reset()
    return n / (time.perf_counter() - t0)


def vector_env_rate(venv: ProcgenMazeVectorEnv, seconds: float) -> float:
    venv.reset(seed=0)
    acts = np.random.default_rng(0).integers(0, 15, size=(1024, venv.num_envs))
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for k in range(100):
            venv.step(acts[(n + k) & 1023])
        n += 100
    return n * venv.num_envs / (time.perf_counter() - t0)


def best(values: list[float | None]) -> float | None:
    got = [v for v in values if v is not None]
    return max(got) if got else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds per measurement")
    ap.add_argument("--repeats", type=int, default=2, help="runs per figure (best is kept)")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--distribution-mode", choices=["easy", "hard"], default="easy")
    ap.add_argument("--venv", default="bench_out/procgen-venv", help="where the procgen2 venv lives")
    ap.add_argument("--skip-procgen", action="store_true", help="measure ours only")
    ap.add_argument("--out", default="bench_out/bench_maze.json")
    args = ap.parse_args()
    mode, num, secs = args.distribution_mode, args.num_envs, args.seconds

    python, note = (
        (None, "skipped (--skip-procgen)") if args.skip_procgen else build_procgen_venv(Path(args.venv))
    )
    print(f"procgen2 baseline: {note}", flush=True)

    ours: dict[str, list[float | None]] = {"gym.make": [], "class": [], f"vector x{num}": []}
    theirs: dict[str, list[float | None]] = {"gym": [], "gym3 x1": [], f"gym3 x{num}": []}
    for rep in range(args.repeats):
        ours["gym.make"].append(single_env_rate(gym.make(PROCGEN_MAZE_ID, distribution_mode=mode), secs))
        ours["class"].append(single_env_rate(ProcgenMazeEnv(distribution_mode=mode), secs))
        ours[f"vector x{num}"].append(
            vector_env_rate(ProcgenMazeVectorEnv(num, distribution_mode=mode), secs)
        )
        if python is not None:
            theirs["gym"].append(procgen_rate(python, "gym", secs, 1, mode))
            theirs["gym3 x1"].append(procgen_rate(python, "gym3", secs, 1, mode))
            theirs[f"gym3 x{num}"].append(procgen_rate(python, "gym3", secs, num, mode))
        print(f"  repeat {rep + 1}/{args.repeats} done", flush=True)

    o = {k: best(v) for k, v in ours.items()}
    t = {k: best(v) for k, v in theirs.items()}
    procgen_single = best([t["gym"], t["gym3 x1"]])
    procgen_batch = t[f"gym3 x{num}"]

    def fmt(x: float | None) -> str:
        return "n/a" if x is None else f"{x:,.0f}"

    def ratio(a: float | None, b: float | None) -> str:
        return "n/a" if a is None or b is None else f"{a / b:.2f}x"

    print(f"\nmaze steps/s, distribution_mode={mode}, num_levels=0, random actions, autoreset included")
    print(
        f"(best of {args.repeats} x {secs:g} s; {os.cpu_count()} CPU cores, possibly shared with other work)\n"
    )
    rows = [
        ("single env", "ours gym.make", o["gym.make"], procgen_single, 0.5),
        ("single env", "ours bare class", o["class"], procgen_single, 0.5),
        (f"{num} envs", "ours VectorEnv", o[f"vector x{num}"], procgen_batch, 1.0),
    ]
    print(f"{'setting':<11} {'ours':<16} {'ours/s':>10} {'procgen/s':>10} {'ratio':>7} {'target':>7}  ok")
    for setting, name, a, b, target in rows:
        ok = "n/a" if a is None or b is None else ("yes" if a / b >= target else "NO")
        print(f"{setting:<11} {name:<16} {fmt(a):>10} {fmt(b):>10} {ratio(a, b):>7} {target:>6.1f}x  {ok}")
    if procgen_single is not None:
        print(
            f"\nprocgen single env: gym {fmt(t['gym'])}/s, gym3 num=1 {fmt(t['gym3 x1'])}/s"
            " (the faster is the baseline)"
        )

    atomic_write_json(
        args.out,
        {
            "distribution_mode": mode,
            "num_envs": num,
            "seconds": secs,
            "repeats": args.repeats,
            "cpu_count": os.cpu_count(),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "procgen_note": note,
            "ours": ours,
            "procgen": theirs,
            "ratio_single": None if procgen_single is None else o["gym.make"] / procgen_single,
            "ratio_batched": None if procgen_batch is None else o[f"vector x{num}"] / procgen_batch,
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
