"""Ways of acting with one trained online agent, scored on the same evaluation tasks: where greedy loses.

Loads a maze online run (``vision-mscp online --out RUN``) and runs the evaluation protocol (far dead-end
goals, the time limit, 5% random moves, ``--episodes`` a split) with:

* ``greedy``: the slow SCP's mean subgoal and pi_l's mode (the paper's greedy policy);
* ``greedy_over_aliases``: the mode over the maze's moves, pi_l's probability summed over actions with the
  same move (Procgen's 3 lefts, 3 rights, 7 no-ops): what the aliases cost the greedy policy;
* ``greedy_revisit_sampled``: greedy, but pi_l sampled at temperature 1 where the episode comes back to a
  frame it stood on (``online.greedy_revisit_temperature: 1``, ``training/evaluate.py: RevisitGreedy``);
* ``scp_mean_policy_sampled``: the SCP's mean subgoal, pi_l always sampled: what the subgoal's noise adds;
* ``sampled``: both sampled at temperature 1, as when exploring (``vision-mscp evaluate --temperature 1``).

Prints one JSON object: success (%) per mode and split. Seeded: the same command gives the same figures.

    .venv/bin/python benchmarks/greedy_modes.py --run runs/table2_cpu/online/mscp/seed_0 --episodes 100
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from vision_mscp.envs.maze_core import action_deltas
from vision_mscp.training.evaluate import RevisitGreedy, evaluate_policy
from vision_mscp.training.online import load_online


def move_classes(action_space_kind: str) -> torch.Tensor:
    """A label per action: actions with the same (d_row, d_col) move share one, in order of first appearance."""
    moves = [tuple(d) for d in action_deltas(action_space_kind).tolist()]
    first = {m: i for i, m in reversed(list(enumerate(moves)))}
    order = {m: k for k, m in enumerate(sorted(first, key=first.get))}
    return torch.tensor([order[m] for m in moves])


def class_mode(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """The most probable action of the class of highest summed probability: (B,) from logits (B, A), labels (A,)."""
    probs = torch.softmax(logits.float(), dim=-1)
    best = (probs @ torch.nn.functional.one_hot(labels).to(probs.dtype)).argmax(-1)
    return probs.masked_fill(labels.unsqueeze(0) != best.unsqueeze(1), -1.0).argmax(-1)


def aliases_mode_fn(agent, labels: torch.Tensor):
    """Greedy over move classes: the SCP's mean subgoal, then :func:`class_mode` of pi_l's logits."""

    @torch.no_grad()
    def act(obs, goal, env):
        base = agent.base
        s, g = base.as_tensor(obs, "obs"), base.as_tensor(goal, "goal")
        w = agent.acting_goal(s, g, 0.0)
        with base.autocast():
            logits = agent.policy_head(agent._policy_features(s, w)).float()
        return class_mode(logits, labels).cpu().numpy().astype(np.int64)

    return act


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="online run directory of a maze run")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes a split")
    args = p.parse_args()
    agent, cfg = load_online(args.run)
    modes = {
        "greedy": lambda obs, goal, env: agent.act(obs, goal),
        "greedy_over_aliases": aliases_mode_fn(agent, move_classes(cfg.online.action_space_kind)),
        "greedy_revisit_sampled": RevisitGreedy(agent, 1.0),
        "scp_mean_policy_sampled": lambda obs, goal, env: agent.act(obs, goal, sample_rows=np.ones(len(obs), bool)),
        "sampled": lambda obs, goal, env: agent.act(obs, goal, temperature=1.0),
    }
    out = {"run": args.run, "method": cfg.online.method, "episodes_per_split": args.episodes, "success": {}}
    t0 = time.perf_counter()
    for name, act in modes.items():
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.online.eval_seed)
            res = evaluate_policy(act, cfg, agent.base.obs_shape, args.episodes)
        out["success"][name] = {split: round(100 * r["success_rate"], 1) for split, r in res.items()}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
