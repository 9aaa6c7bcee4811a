"""Is a pretraining run's SCP stuck, or are its targets hard? Refit the SCPs on the run's frozen value.

    .venv/bin/python benchmarks/refit_planners.py --run RUN --out RUN_REFIT --steps 2000            # fresh SCPs
    .venv/bin/python benchmarks/refit_planners.py --run RUN --out RUN_CONT --steps 1000 --continue  # the run's own
    vision-mscp eval-pretrain --run RUN_REFIT ...                                                     # its ceilings

The value (V, phi and the Polyak target) stays as the run left it, so Eq. 6's targets phi([s_{t+k} ; s_t]) and
advantages V(s_{t+k}, g) - V(s_t, g) stand still. The slow and fast SCPs (freshly initialised, or with
``--continue`` the run's own, with new Adam states) train on them for ``--steps`` batches of the run's sampler,
each step both planners, at the run's rate and gradient clip. Every 250 steps it prints each planner's latent
error (the squared distance of its re-normalised mean to the target, as metrics.csv's ``*_latent_mse``) and its
encoder's feature spread (``*_feature_std``). A fresh planner that fits far better than the run's own, which
does not move when continued, was stuck (for instance an encoder that gives every (g, s) the same features).
``--out`` gets a copy of the run with the refitted planners in its ``model.pt``, for ``eval-pretrain`` and
``online``. One thread unless ``--threads``; fp32.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from vision_mscp.agents import MSCPAgent
from vision_mscp.agents.mscp import gradient_norm
from vision_mscp.data import open_dataset
from vision_mscp.data.sampler import passive_goal_sampler
from vision_mscp.nets.heads import length_normalize
from vision_mscp.training.pretrain import MODEL_FILE, load_pretrained, training_observations

PLANNERS = ("slow", "fast")


def refit(run: Path, out: Path, steps: int, keep_own: bool, seed: int) -> dict[str, float]:
    """Trains the planners of ``run`` on its frozen value; writes the copy to ``out``; returns the last errors."""
    trained, cfg = load_pretrained(run)
    ds = open_dataset(cfg.data.path)
    frames = training_observations(ds, cfg.data.observations)
    sampler = passive_goal_sampler(frames, ds.episodes, cfg, seed=seed)
    torch.manual_seed(seed)
    agent = MSCPAgent(trained.obs_shape, cfg.network, cfg.agent)
    if keep_own:
        agent.load_state_dict(trained.state_dict())
    else:
        agent.value_net.load_state_dict(trained.value_net.state_dict())
        agent.target_value_net.load_state_dict(trained.target_value_net.state_dict())
    planners = {name: getattr(agent, f"{name}_scp") for name in PLANNERS}
    errors: dict[str, list[float]] = {name: [] for name in PLANNERS}
    spreads: dict[str, list[float]] = {name: [] for name in PLANNERS}
    t0 = time.perf_counter()
    for step in range(1, steps + 1):
        tb = agent.batch_to_torch(sampler.sample(cfg.train.batch_size, ks=agent.target_offsets))
        agent.train()
        targets = agent.scp_targets(tb)  # Eq. 6's advantages and latents of the frozen value
        goal_and_state = agent.pair_input(tb.planner_goals, tb.observations)
        for name, planner in planners.items():
            loss, _, mean, _, spread = planner.awr_loss(goal_and_state, targets[f"z_{name}"], targets[f"adv_{name}"],
                                                        cfg.agent.scp_beta(name), cfg.agent.awr_max_weight)
            group = f"{name}_scp"  # the agent's own Adam (fresh state) and clip rule for this planner
            agent.optimizers[group].zero_grad(set_to_none=True)
            loss.backward()
            params = agent.param_groups[group]
            agent._clip_gradients({group: params}, {f"grad_norm_{group}": float(gradient_norm(params))})
            agent.optimizers[group].step()
            errors[name].append(float((length_normalize(mean.detach()) - targets[f"z_{name}"]).pow(2).sum(-1).mean()))
            spreads[name].append(float(spread))
        if step % 250 == 0 or step == steps:
            print(f"step {step}: " + "  ".join(
                f"{name} latent_mse {np.mean(errors[name][-250:]):.2f} feature_std {np.mean(spreads[name][-250:]):.3f}"
                for name in PLANNERS) + f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    for name in ("config.yaml", "summary.json"):
        if (run / name).exists():
            shutil.copy(run / name, out / name)
    blob = torch.load(run / MODEL_FILE, map_location="cpu", weights_only=False)
    state = agent.state_dict()
    blob["agent"] = {k: state.get(k, v) for k, v in blob["agent"].items()}
    tmp = out / (MODEL_FILE + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(out / MODEL_FILE)
    return {name: float(np.mean(errors[name][-250:])) for name in PLANNERS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, type=Path, help="a finished pretraining run (its model.pt)")
    ap.add_argument("--out", required=True, type=Path, help="where the copy with the refitted planners goes")
    ap.add_argument("--steps", type=int, default=2000, help="batches to fit on (default 2000)")
    ap.add_argument("--continue", dest="keep_own", action="store_true",
                    help="go on training the run's own planners instead of fresh ones")
    ap.add_argument("--seed", type=int, default=1, help="the sampler's and the fresh planners' seed (default 1)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = ap.parse_args()
    if args.out.resolve() == args.run.resolve():
        raise SystemExit(f"--out {args.out}: is the run itself; name a new folder")
    if args.out.exists() and any(args.out.iterdir()):
        raise SystemExit(f"--out {args.out}: exists and is not empty; name a new folder")
    if not (args.run / MODEL_FILE).exists():
        raise SystemExit(f"{args.run}: no {MODEL_FILE}; refit a finished pretraining run")
    torch.set_num_threads(args.threads)
    refit(args.run, args.out, args.steps, args.keep_own, args.seed)
    print(f"wrote {args.out / MODEL_FILE}")


if __name__ == "__main__":
    main()
