"""How long ``vision-mscp --help`` and ``data-tools --help`` take, against starting Python itself.

    .venv/bin/python benchmarks/bench_cli_help.py [--runs 15]

Each command runs as a fresh subprocess, as a person types it (the console scripts next to this Python, else
``python -m``), ``--runs`` times, interleaved; the baseline ``python -c pass`` is measured in the same run, the
same way. Prints the median wall time of each in seconds and its ratio to the baseline. Target:
``vision-mscp --help`` under 0.5 s; building the parser imports no torch.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path


def commands() -> dict[str, list[str]]:
    """What to time: the baseline, then each command's --help."""
    bin_dir = Path(sys.executable).parent
    out = {"python -c pass": [sys.executable, "-c", "pass"]}
    for script, module in (("vision-mscp", "vision_mscp"), ("data-tools", "data_tools")):
        exe = bin_dir / script
        out[f"{script} --help"] = [str(exe), "--help"] if exe.is_file() else [sys.executable, "-m", module, "--help"]
    return out


def time_once(argv: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=15, help="runs of each command (the median is reported)")
    args = ap.parse_args()
    cmds = commands()
    times: dict[str, list[float]] = {name: [] for name in cmds}
    for argv in cmds.values():  # warm the file cache once
        time_once(argv)
    for _ in range(args.runs):
        for name, argv in cmds.items():  # interleaved: a busy spell hits every command alike
            times[name].append(time_once(argv))
    base = statistics.median(times["python -c pass"])
    print(f"median of {args.runs} runs each ({sys.executable})")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"  {name:<22} {med:6.3f} s   {med / base:5.1f}x python -c pass   (min {min(ts):.3f} s)")


if __name__ == "__main__":
    main()
