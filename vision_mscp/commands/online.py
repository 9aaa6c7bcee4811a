"""``vision-mscp online``: Algorithm 2 or a baseline preset (the library side is :mod:`vision_mscp.training.online`)."""

from __future__ import annotations

import json
from pathlib import Path

from vision_mscp.commands import DefaultsHelpFormatter, out_of_space_guard


def cmd_online(args) -> int:
    from vision_mscp.config import load_config
    from vision_mscp.training.evaluate import format_results
    from vision_mscp.training.online import CONFIG_FILE, build_online_config, online
    from vision_mscp.training.stop import stopped_exit_status

    overrides = list(args.set or [])
    saved = Path(args.out) / CONFIG_FILE
    if args.resume and args.config is None and saved.exists():
        cfg = load_config(saved, overrides)
    else:
        cfg = build_online_config(args.config, args.pretrained, overrides)
    with out_of_space_guard(args.out, "online"):
        summary = online(cfg, args.out, pretrained=args.pretrained, resume=args.resume, progress=not args.quiet)
    where, resume = f"{summary['env_steps']} env steps", f"vision-mscp online --out {args.out} --resume"
    if args.json:
        print(json.dumps(summary, default=float))
        return 0 if summary.get("already_finished") else stopped_exit_status(summary, where, resume)
    if summary.get("already_finished"):
        print(f"{args.out}: online run already finished at {summary['env_steps']} env steps; nothing to do (to go "
              f"further, resume with --set online.env_steps=N, N > {summary['env_steps']})")
        return 0
    state = "finished" if summary["finished"] else "stopped"
    line = f"online {summary['method']} {state} at {summary['env_steps']} env steps, {summary['grad_steps']} " \
           f"gradient steps, after {summary['seconds']:.1f} s"
    if "final_eval" in summary:
        line += "; greedy " + format_results(summary["final_eval"])
    if "final_eval_sampled" in summary:
        line += "; sampled at temperature " + f"{cfg.agent.exploration_temperature:g} " + \
            format_results(summary["final_eval_sampled"])
    print(line)
    print(json.dumps({k: v for k, v in summary.items() if k != "last_metrics"}))
    return stopped_exit_status(summary, where, resume)


def register(subparsers) -> None:
    from vision_mscp.agents.presets import PRESETS  # no torch: the method table only

    p = subparsers.add_parser(
        "online",
        help="online RL from a pretrained MSCP agent (Algorithm 2), or any baseline preset",
        formatter_class=DefaultsHelpFormatter,
        description=(
            "Online phase of MSCP: roll out the slow SCP's subgoals and the low-level policy in num_envs "
            "workers, store frames in a replay buffer relabelled like the passive data, fine-tune V (half "
            "online, half offline), learn V_f (Eq. 11) and the policy (Eq. 12, online data only), "
            f"optionally the SCPs. Methods (online.method): {', '.join(PRESETS)}. Evaluates periodically "
            "(eval.csv) and at the end."
        ),
    )
    p.add_argument("--config", help="online YAML (see configs/online_*.yaml); applied on top of the pretrained config")
    p.add_argument("--run", "--pretrained", dest="pretrained", metavar="RUN",
                   help="the pretraining run to start from (not needed for online_only); --pretrained: the old "
                        "spelling, kept for one release")
    p.add_argument("--out", required=True, metavar="RUN2", help="online run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN2 from its last checkpoint")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config key, e.g. online.method=hiql or online.env_steps=100000")
    p.add_argument("--json", action="store_true",
                   help="print only the summary as one JSON object (with the last logged metrics and evaluations)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar (nor progress lines off a terminal)")
    p.set_defaults(func=cmd_online)
