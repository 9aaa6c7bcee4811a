"""Online-update throughput: the frozen-trunk latent update against the full Algorithm 2 update, same run.

    .venv/bin/python benchmarks/bench_online.py [--config configs/online_procgen_maze_cpu.yaml] [--seconds 20]

On a collected small-maze dataset (30x30 frames, the CPU recipe's; ``--size``) and a pretraining-sized agent of ``configs/procgen_maze_cpu.yaml``
(untrained: speed does not depend on the weights), in one run and on the same threads:

* **full**: ``OnlineMSCP.online_update`` on an online and an offline batch of ``--full-batch`` frames each
  (V and both SCPs fine-tuned, V_f and pi_l: what ``online.update: full`` runs);
* **latent**: ``OnlineMSCP.latent_update`` on ``--latent-batch`` cached rows (pi_l and V_f only);
* **caching**: ``OnlineMSCP.episode_latents`` on 101-frame episodes, the one-off cost of a transition
  entering the latent replay, toward its episode's last frame and toward the config's ``online.latent_goals``
  goals from its future (at least 1);
* **acting**: ``OnlineMSCP.act`` on 8 workers' frames (slow SCP + policy), the cost of an env step
  besides the env itself;
* the whole loop: ``vision-mscp online`` in each mode for ``--loop-steps`` env steps with the config's
  update ratio, as env steps/s and gradient steps/s.

Each row prints steps/s, samples/s (gradient steps x batch rows) and the ratio to the full update.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from data_tools.collect import CollectConfig, collect
from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.agents.online import ActionSpec, OnlineMSCP
from vision_mscp.agents.presets import method_spec
from vision_mscp.config import config_to_dict, deep_merge, load_config
from vision_mscp.config_files import read_yaml
from vision_mscp.data import GoalSampler, open_dataset
from vision_mscp.data.latent_replay import LatentReplay, future_goal_index
from vision_mscp.runtime import cpu_has_native_bf16
from vision_mscp.training.online import build_online_config, online
from vision_mscp.training.pretrain import pretrain

ROOT = Path(__file__).resolve().parents[1]


def timed(fn, seconds: float) -> float:
    """Calls of ``fn`` per second over about ``seconds`` (after one warm-up call)."""
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def loop_rates(cfg_path: Path, pre: Path, tmp: Path, update: str, steps: int) -> tuple[float, float]:
    # 10 random steps a worker, not the config's hundreds, and episodes of 25 steps (the latent replay fills as
    # episodes end): a short loop then measures updates, not the warm-up
    sets = [f"online.env_steps={steps}", "online.warmup_steps=10", "online.max_episode_steps=25",
            "online.eval_every=0", "online.eval_episodes=2",
            "online.log_every=100000000",
            "online.checkpoint_every=100000000", f"online.update={update}", "online.save_replay=false"]
    if update == "latent":
        sets.append("online.policy_goal_rep_grad=false")
    cfg = build_online_config(cfg_path, pre, sets)
    summary = online(cfg, tmp / f"loop-{update}", pretrained=pre, progress=False)
    return summary["env_steps"] / summary["seconds"], summary["grad_steps"] / summary["seconds"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/online_procgen_maze_cpu.yaml", help="online YAML")
    ap.add_argument("--pretrain-config", default="configs/procgen_maze_cpu.yaml")
    ap.add_argument("--seconds", type=float, default=20.0, help="timing window per measurement")
    ap.add_argument("--full-batch", type=int, default=32, help="each of the full update's two batches")
    ap.add_argument("--latent-batch", type=int, default=256)
    ap.add_argument("--loop-steps", type=int, default=0,
                    help="env steps of each whole-loop run, with 10 random steps a worker and 25-step episodes (0: skip); "
                         "the full update runs at the config's batch and update ratio, a few gradient steps/s")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", type=int, default=30, help="frame size of the collected data (the CPU recipe's: 30)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench-online-"))
    try:
        collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=10, episodes=40, max_steps=100,
                              distribution="small", frame_size=args.size), tmp / "data", fmt="dataset", progress=False)
        ds = open_dataset(tmp / "data")
        online_yaml = read_yaml(ROOT / args.config) or {}
        pre_cfg = load_config(ROOT / args.pretrain_config, [f"data.path={tmp / 'data'}", "train.device=cpu"])
        from vision_mscp.config import config_from_dict

        cfg = config_from_dict(deep_merge(config_to_dict(pre_cfg), online_yaml), source=args.config)
        base = MSCPAgent.from_config(cfg, ds.frame_shape, device="cpu")
        agent = OnlineMSCP(base, ActionSpec("discrete", 15), method_spec("mscp"), cfg.online, seed=1)
        sampler = GoalSampler.from_dataset(ds, **cfg.goal_sampler_kwargs(), seed=0)
        rng = np.random.default_rng(0)
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores, native bf16: "
              f"{cpu_has_native_bf16()} (used: {base.use_cpu_bf16}); {args.pretrain_config} networks, {args.size}x{args.size} frames")

        on = sampler.sample(args.full_batch, ks=base.target_offsets)
        off = sampler.sample(args.full_batch, ks=base.target_offsets)
        acts = rng.integers(0, 15, size=args.full_batch)
        full = timed(lambda: agent.online_update(on, off, acts), args.seconds)

        starts, stops = ds.episodes.starts[:10], ds.episodes.stops[:10]
        episodes = [np.asarray(ds.frames[a:b]) for a, b in zip(starts, stops, strict=True)]
        transitions = sum(len(ep) - 1 for ep in episodes)

        def caching_rate(goal_index_of) -> tuple[float, list[dict[str, np.ndarray]]]:
            """Transitions cached a second over ``episodes``, each toward ``goal_index_of(T)``'s goals, and the rows."""
            t0 = time.perf_counter()
            rows = [agent.episode_latents(ep, goal_index_of(len(ep) - 1)) for ep in episodes]
            return transitions / (time.perf_counter() - t0), rows

        caching, cached = caching_rate(lambda n: None)
        lr = LatentReplay(100_000, seed=0)
        for rows in cached:
            rows["actions"] = rng.integers(0, 15, size=len(rows["features"]))
            lr.add_episode(rows)
        goals = max(cfg.online.latent_goals, 1)
        caching_k, _ = caching_rate(lambda n: future_goal_index(n, goals, rng))
        latent = timed(lambda: agent.latent_update(lr.sample(args.latent_batch)), args.seconds)
        obs = np.asarray(ds.frames[:8])
        acting = 8 * timed(lambda: agent.act(obs, obs[::-1].copy(), temperature=1.0), args.seconds / 2)

        print(f"{'what':<44}{'steps/s':>10}{'rows/s':>12}{'vs full':>9}")
        print(f"{'full update (batches ' + str(args.full_batch) + ' + ' + str(args.full_batch) + ')':<44}"
              f"{full:>10.2f}{full * 2 * args.full_batch:>12.0f}{1.0:>8.2f}x")
        print(f"{'latent update (batch ' + str(args.latent_batch) + ')':<44}{latent:>10.2f}"
              f"{latent * args.latent_batch:>12.0f}{latent / full:>8.2f}x")
        print(f"{'caching: transitions entering the latent replay':<44}{caching:>10.1f}")
        print(f"{'  the same, ' + str(goals) + ' future goals a transition':<44}{caching_k:>10.1f}"
              f"{'':>12}{caching_k / caching:>8.2f}x of one goal")
        print(f"{'acting: env steps (8 workers, SCP + policy)':<44}{acting:>10.1f}")
        if args.loop_steps:
            pretrain(load_config(ROOT / args.pretrain_config, [f"data.path={tmp / 'data'}", "train.device=cpu",
                                                                "train.steps=2", "train.log_every=1"]),
                     tmp / "pre", progress=False)
            for update in ("full", "latent"):
                env_rate, grad_rate = loop_rates(ROOT / args.config, tmp / "pre", tmp, update, args.loop_steps)
                print(f"{'loop, online.update=' + update + ' (gradient steps)':<44}{grad_rate:>10.2f}"
                      f"   env steps/s {env_rate:.1f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
