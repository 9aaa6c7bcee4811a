"""``vision-mscp evaluate``: goal-reaching success of an online run (:mod:`vision_mscp.training.evaluate`)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from vision_mscp.commands import DefaultsHelpFormatter
from vision_mscp.errors import UserError

# The library's functions, imported when called (building the parser imports no torch); module-level names,
# so a test can replace them.


def load_online(run: str | Path, device: str = "cpu") -> tuple[Any, Any]:
    """:func:`vision_mscp.training.online.load_online`: the (OnlineMSCP, config) of an online run."""
    from vision_mscp.training.online import load_online as load

    return load(run, device=device)


def evaluate_agent(agent: Any, cfg: Any, episodes: int | None = None, temperature: float = 0.0) -> dict[str, Any]:
    """:func:`vision_mscp.training.evaluate.evaluate_agent`: success per split."""
    from vision_mscp.training.evaluate import evaluate_agent as evaluate

    return evaluate(agent, cfg, episodes, temperature=temperature)


def format_results(results: dict[str, Any]) -> str:
    """:func:`vision_mscp.training.evaluate.format_results`: one line of success per split."""
    from vision_mscp.training.evaluate import format_results as fmt

    return fmt(results)


def cmd_evaluate(args) -> int:
    from vision_mscp.atomic import atomic_write_json
    from vision_mscp.runtime import resolve_device

    agent, cfg = load_online(args.run, device=str(resolve_device(args.device)))  # "auto": cuda if present, else cpu
    if args.revisit_temperature is not None:
        if args.revisit_temperature < 0:
            raise UserError(f"--revisit-temperature must be >= 0, got {args.revisit_temperature}")
        cfg = dataclasses.replace(cfg, online=dataclasses.replace(
            cfg.online, greedy_revisit_temperature=args.revisit_temperature))
    if args.goals is not None:
        from vision_mscp.training.rollout import is_procgen_maze

        if is_procgen_maze(cfg.online.env_id):
            raise UserError(f"--goals {args.goals}: the MuJoCo mazes' evaluation goals; {cfg.online.env_id} is "
                            "scored on its train and test levels")
        cfg = dataclasses.replace(cfg, online=dataclasses.replace(cfg.online, eval_goals=args.goals))
    t0 = time.perf_counter()
    results = evaluate_agent(agent, cfg, args.episodes, temperature=args.temperature)
    out = {"run": str(Path(args.run)), "method": cfg.online.method, "env_id": cfg.online.env_id,
           "temperature": args.temperature, "revisit_temperature": cfg.online.greedy_revisit_temperature,
           "episodes_per_split": args.episodes or cfg.online.eval_episodes, "splits": results,
           "seconds": round(time.perf_counter() - t0, 2)}
    if args.output:
        atomic_write_json(args.output, out)
    print(json.dumps(out) if args.json else format_results(results))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="goal-reaching success of an online run (50 train + 50 held-out maze levels)",
        formatter_class=DefaultsHelpFormatter,
        description=(
            "Evaluate an online run (vision-mscp online --out RUN) with the references' protocol: dead-end "
            "goals far from the start, greedy actions with 5% random moves, success = reaching the goal "
            "cell within the time limit; 50 episodes on training levels and 50 on held-out test levels "
            "(MuJoCo mazes: the fixed tasks 1..5). Reports success per split and the mean episode length "
            "of the successes."
        ),
    )
    p.add_argument("--run", required=True, metavar="RUN", help="online run directory (model.pt or a checkpoint)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per split (default: online.eval_episodes)")
    p.add_argument("--device", default="auto", help="torch device: auto (cuda if present, else cpu), cpu, cuda[:N], mps")
    p.add_argument("--temperature", type=float, default=0.0,
                   help="0 (default): greedy actions, the protocol's; > 0: sample the slow SCP and the policy with "
                        "their std / logits scaled by it, as when exploring (1.0)")
    p.add_argument("--revisit-temperature", type=float, default=None, metavar="T",
                   help="greedy actions only: sample the policy at T where an episode comes back to a frame it "
                        "stood on (0: always the greedy action, the paper's); default: the run's "
                        "online.greedy_revisit_temperature")
    p.add_argument("--goals", choices=("tasks", "random"), default=None,
                   help="MuJoCo mazes: the fixed tasks 1..5, or random start and goal cells (drawn from "
                        "online.eval_seed, the same for every run); default: the run's online.eval_goals")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", "--output", dest="output", metavar="FILE",
                   help="also write the JSON to FILE (atomically); --output: the old spelling, kept for one release")
    p.set_defaults(func=cmd_evaluate)
