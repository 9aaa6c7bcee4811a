"""``vision-mscp eval-pretrain``: score a pretraining run against maze ground truth (:mod:`vision_mscp.training.eval_pretrain`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from vision_mscp.commands import DefaultsHelpFormatter
from vision_mscp.errors import UserError


def cmd_eval_pretrain(args) -> int:
    import torch

    with torch.no_grad():  # scoped: an in-process caller (a test, a notebook) keeps autograd afterwards
        return _cmd_eval_pretrain(args)


def _cmd_eval_pretrain(args) -> int:
    from vision_mscp.agents.mscp import MSCPAgent
    from vision_mscp.atomic import atomic_write_json
    from vision_mscp.envs.maze_core import level_seeds
    from vision_mscp.training.ceilings import protocol_config
    from vision_mscp.training.eval_pretrain import (
        evaluate_pretraining,
        format_report,
        load_scored_agent,
        training_levels,
    )

    agent, cfg = load_scored_agent(args.run, args.step)
    if "ProcgenMaze" not in args.env:
        return _cmd_eval_state_maze(args, agent, cfg)
    seeds, dist = training_levels(cfg.data.path)
    if args.train_levels is not None:
        seeds = level_seeds("train", args.train_levels)
    if seeds is None:
        raise UserError(f"{cfg.data.path}: the dataset has no level_id sidecar; say which levels it covers with --train-levels N")
    distribution = args.distribution or dist or "easy"
    baseline = MSCPAgent(agent.obs_shape, cfg.network, cfg.agent, seed=cfg.train.seed + 12345)
    baseline.eval()
    try:
        protocol = protocol_config(cfg, seeds, distribution, args.max_steps or 100, args.random_prob)
    except ValueError as e:
        raise UserError(f"{cfg.data.path}: {e}; say which levels it covers with --train-levels N") from None
    report = evaluate_pretraining(agent, cfg.agent.slow_horizon, seeds, distribution, test_levels=args.test_levels,
                                  value_pairs=args.pairs, scp_pairs=args.scp_pairs, seed=args.seed,
                                  baseline_agent=baseline, protocol=protocol, ceiling_episodes=args.episodes,
                                  table_goals=args.table_goals, discount=cfg.agent.discount)
    report["run"] = str(args.run)
    if args.step is not None:
        report["step"] = args.step
    name = "eval_pretrain.json" if args.step is None else f"eval_pretrain_step_{args.step}.json"
    atomic_write_json(Path(args.run) / name, report)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


def _cmd_eval_state_maze(args, agent: Any, cfg: Any) -> int:
    from vision_mscp.atomic import atomic_write_json
    from vision_mscp.data import open_dataset
    from vision_mscp.envs import ANT_MAZE_IDS, POINT_MAZE_IDS
    from vision_mscp.training.eval_pretrain import evaluate_state_maze, format_report
    from vision_mscp.training.pretrain import training_observations

    if args.env not in (*POINT_MAZE_IDS, *ANT_MAZE_IDS):
        raise UserError(f"--env {args.env}: eval-pretrain knows vision_mscp/ProcgenMaze-v0 and the MuJoCo mazes")
    dataset = open_dataset(cfg.data.path)
    if "agent_xy" not in dataset.sidecar_names:
        raise UserError(f"{cfg.data.path}: no agent_xy sidecar; collect the dataset with data-tools collect")
    layout = args.env.split("-")[1].lower()
    report = evaluate_state_maze(agent, dataset, training_observations(dataset, cfg.data.observations), layout,
                                 pairs=args.pairs, seed=args.seed)
    if args.episodes > 0:
        from vision_mscp.training.maze_ceilings import (
            cell_step_accuracy,
            exact_scorer,
            lookahead_success,
            slow_subgoal_scorer,
            subgoal_line_of_sight,
            value_scorer,
        )

        obs_shape = tuple(agent.obs_shape)  # the envs give what the agent reads: states, or frames at its size
        scorers = {"value": value_scorer(agent), "slow": slow_subgoal_scorer(agent)}
        for part, scorer in scorers.items():
            steps = cell_step_accuracy(scorer, args.env, obs_shape)
            report[f"{part}_step_accuracy"] = steps["step_accuracy"]
            report[f"{part}_task_step_accuracy"] = steps["task_step_accuracy"]
            report[f"{part}_wrong_cells"] = steps["wrong_cells"]
            report[f"{part}_wrong_steps"] = steps["wrong_steps"]
        for name, scorer in (("value_greedy", scorers["value"]), ("slow_greedy", scorers["slow"]),
                             ("exact_greedy", exact_scorer)):
            r = lookahead_success(scorer, args.env, obs_shape, args.episodes, seed=args.seed, max_steps=args.max_steps)
            report[f"{name}_success"] = r["success_rate"]
            report[f"{name}_task_success"] = r["task_success_rates"]
        # on frames every (position, candidate) pair is a CNN pass: fewer positions, cell centres as candidates
        sight = subgoal_line_of_sight(agent, args.env, seed=args.seed,
                                      **({} if len(obs_shape) == 1 else {"states_per_cell": 4, "candidates_per_side": 1}))
        for key in ("usable", "task_usable", "start_usable", "cell_usable"):
            report[f"slow_subgoal_{key}"] = sight[key]
        report["ceiling_protocol"] = {"episodes": args.episodes, "tasks": "1-5", "max_steps": args.max_steps or "the id's"}
    report["run"] = str(args.run)
    atomic_write_json(Path(args.run) / "eval_pretrain.json", report)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval-pretrain", help="score a pretraining run with maze ground truth (value Spearman, subgoal progress)",
        description=(
            "Render every free cell of training and held-out maze levels and score the pretrained value "
            "and SCPs against true shortest-path distances, and measure the ceilings: the success of agents "
            "that know the maze's one-step dynamics and walk up V, toward the slow SCP's subgoal, or along the "
            "fast SCP's prediction, under the evaluation protocol. RUN may be a pretraining or an online run. "
            "Writes RUN/eval_pretrain.json."
        ),
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("--run", required=True, help="pretraining run directory")
    p.add_argument("--env", default="vision_mscp/ProcgenMaze-v0",
                   help="vision_mscp/ProcgenMaze-v0 (rendered levels, BFS truth) or a MuJoCo maze id "
                        "(dataset states, geodesic truth; the wall score ranks pairs within bins of equal "
                        "Euclidean distance)")
    p.add_argument("--distribution", choices=["easy", "hard", "small"], default=None,
                   help="maze distribution (default: what the dataset was collected with, else easy)")
    p.add_argument("--train-levels", type=int, default=None, metavar="N",
                   help="training levels are [0, N) (default: the dataset's level_id sidecar)")
    p.add_argument("--test-levels", type=int, default=20, metavar="N", help="held-out test levels")
    p.add_argument("--pairs", type=int, default=2000, help="(s, g) pairs per split for the value")
    p.add_argument("--scp-pairs", type=int, default=200, help="(s, g) pairs for the SCP metrics")
    p.add_argument("--episodes", type=int, default=50, metavar="N",
                   help="episodes a split for the ceilings (the lookahead agents' success; on the MuJoCo mazes "
                        "in all, over the fixed tasks 1-5), 0 to skip them")
    p.add_argument("--max-steps", type=int, default=None, metavar="T",
                   help="time limit of a ceiling episode (default: 100 on the Procgen maze, as "
                        "configs/online_procgen_maze_cpu.yaml; the id's on the MuJoCo mazes)")
    p.add_argument("--random-prob", type=float, default=0.05, metavar="P",
                   help="probability of a random move in a ceiling episode, the references'")
    p.add_argument("--table-goals", type=int, default=8, metavar="N",
                   help="goals a level for value_step_accuracy and value_by_distance, 0 to skip them")
    p.add_argument("--step", type=int, default=None, metavar="N",
                   help="score the run's checkpoint of step N (checkpoints/step_N.pt) instead of its final model")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampled levels and (s, g) pairs")
    p.add_argument("--json", action="store_true", help="print the full JSON report")
    p.set_defaults(func=cmd_eval_pretrain)
