"""MSCP pretraining on a passive dataset (paper Algorithm 3), CleanRL style: one loop, top to bottom.

    sample a goal-relabelled batch -> agent.pretrain_update (Eq. 5 value, Eq. 6 SCPs, Polyak)
    -> log -> checkpoint

The run directory holds ``config.yaml`` (the full resolved config), ``metrics.csv``, ``tb/``
(TensorBoard), ``checkpoints/`` and, at the end, ``model.pt`` and ``summary.json``.

Resuming (``resume=True``) restores the networks, optimisers, the sampler's and every global RNG,
and the metric accumulators, so a run killed and resumed reaches the same final state as an
uninterrupted one with the same seed (within float tolerance).

Data parallel: under ``torchrun`` (``WORLD_SIZE > 1``) each rank samples its own batches (seeded
by rank) and the gradients are all-reduced (mean) before every step, so all replicas stay equal.
Rank 0 alone writes logs and checkpoints.
"""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from tqdm import tqdm

from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.atomic import atomic_write_json
from vision_mscp.config import (
    PretrainConfig,
    config_from_dict,
    config_to_dict,
    load_config,
    resolve_device,
    save_config,
    seed_everything,
)
from vision_mscp.data import GoalSampler, open_dataset
from vision_mscp.errors import UserError
from vision_mscp.training.checkpoint import (
    check_run_dir,
    finished_run_summary,
    latest_checkpoint,
    load_checkpoint,
    load_final_or_latest,
    plain_data,
    rng_state,
    save_checkpoint,
    save_torch_file,
    set_rng_state,
)
from vision_mscp.training.logger import RunLogger, format_metrics
from vision_mscp.training.stop import StopRequest, stopped_exit_status

CONFIG_FILE = "config.yaml"
MODEL_FILE = "model.pt"
SUMMARY_FILE = "summary.json"
BAR_KEYS = ["value_loss", "slow_scp_loss", "fast_scp_loss", "goal_rep_std"]


@dataclass
class DistInfo:
    """Where this process sits in a data-parallel job (rank 0 of 1 when not distributed)."""

    rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> DistInfo:
    """Join the torchrun job if there is one (gloo on CPU, nccl on GPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return DistInfo(rank=dist.get_rank(), world_size=dist.get_world_size())


def allreduce_mean_gradients(params: list[torch.nn.Parameter]) -> None:
    """Average the gradients over the ranks in one flat all-reduce (missing grads count as zero)."""
    world = dist.get_world_size()
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world
    offset = 0
    for p, g in zip(params, grads, strict=True):
        n = g.numel()
        if p.grad is None:
            p.grad = flat[offset : offset + n].view_as(p).clone()
        else:
            p.grad.copy_(flat[offset : offset + n].view_as(p))
        offset += n


def training_observations(dataset, name: str):
    """The array the agent learns from: the frames, or a per-frame sidecar (state variants)."""
    if name == "frames":
        return dataset.frames
    arr = dataset.sidecar(name)
    if arr.ndim != 2 or arr.dtype.kind != "f":
        raise UserError(f"{dataset.root}: sidecar {name!r} is {arr.dtype} {arr.shape}; state observations must be float (N, D)")
    return arr


def replica_divergence(model: torch.nn.Module) -> float:
    """Largest absolute difference between this rank's parameters and rank 0's, over all ranks."""
    flat = torch.cat([p.detach().reshape(-1).float() for p in model.parameters()])
    ref = flat.clone()
    dist.broadcast(ref, src=0)
    diff = (flat - ref).abs().max().reshape(1)
    dist.all_reduce(diff, op=dist.ReduceOp.MAX)
    return float(diff.item())


def pretrain(
    cfg: PretrainConfig,
    run_dir: str | os.PathLike,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    verify: bool = True,
) -> dict[str, Any]:
    """Run (or resume) MSCP pretraining; returns the summary written to ``RUN/summary.json``.

    ``stop_after`` ends the loop early after that many steps in this call (tests use it to
    simulate an interruption); the checkpoint schedule is unchanged. ``verify``: check the
    dataset's sha256 sums on opening it (``frames.npy`` once after each change; see
    :func:`~vision_mscp.data.dataset.open_dataset`).
    """
    run_dir = Path(run_dir)
    cfg.validate()
    check_finite_settings(cfg)
    if not cfg.data.path:
        raise UserError("no dataset: give --dataset DIR (or --set data.path=DIR)")
    device = resolve_device(cfg.train.device)
    if device.type == "cuda" and "LOCAL_RANK" in os.environ:
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))  # one GPU per torchrun rank
    # an absolute dataset path: the run's config (read again by eval-pretrain, online, viz) must not
    # depend on the directory the command was started from
    cfg.data.path = str(Path(cfg.data.path).resolve())
    dataset = open_dataset(cfg.data.path, checksums=verify)  # bad data fails here, before RUN is created
    observations = training_observations(dataset, cfg.data.observations)
    dinfo = init_distributed(device)
    if dinfo.is_main:
        check_run_dir(cfg, run_dir, resume, may_change="train.steps", config_file=CONFIG_FILE)
    done = finished_run_summary(run_dir, SUMMARY_FILE, MODEL_FILE, "steps", cfg.train.steps) if resume else None
    if done is not None:  # nothing to do: the run, its model and its summary stay as they are
        return {**done, "already_finished": True}

    # ---- data, agent, optimisers (all of them built before RUN is written: a failure leaves nothing)
    seed_everything(cfg.train.seed + dinfo.rank)
    try:
        sampler = GoalSampler(
            observations, dataset.episodes, **cfg.goal_sampler_kwargs(), seed=cfg.train.seed * 1000 + dinfo.rank,
            with_previous=cfg.agent.next_frame_coef > 0,
        )
    except ValueError as exc:
        raise UserError(f"{dataset.root}: {exc}; pretraining needs episodes of two frames or more") from None
    try:
        agent = MSCPAgent.from_config(cfg, observations.shape[1:], device=device)
    except ValueError as exc:
        raise UserError(f"the run's settings cannot build the agent ({exc}); fix the config or --set") from None
    if dinfo.world_size > 1:
        agent.grad_sync = allreduce_mean_gradients
    ks = agent.target_offsets
    if dinfo.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, run_dir / CONFIG_FILE)
    if dinfo.world_size > 1:
        dist.barrier()

    # ---- resume
    # per-figure sums and counts since the last log row (SCP figures come every agent.scp_update_every steps)
    start_step, accum, accum_n, elapsed_before = 0, {}, {}, 0.0
    metrics: dict[str, float] = {}  # the last log row's figures
    ckpt_path = latest_checkpoint(run_dir) if resume else None
    if ckpt_path is not None:
        ckpt = load_checkpoint(ckpt_path, map_location=device)
        agent.load_state_dict(ckpt["agent"])
        agent.load_optimizer_state_dict(ckpt["optimizers"])
        agent.num_updates = ckpt.get("num_updates", ckpt["step"])
        rng = ckpt["rng"][dinfo.rank] if isinstance(ckpt["rng"], list) else ckpt["rng"]
        set_rng_state(rng, {"sampler": sampler.rng})
        start_step = int(ckpt["step"])
        accum, accum_n = ckpt.get("accum", {}), ckpt.get("accum_n", {})
        if isinstance(accum_n, int):  # checkpoints of before per-figure counts
            accum_n = dict.fromkeys(accum, accum_n)
        elapsed_before = float(ckpt.get("elapsed", 0.0))
        metrics = dict(ckpt.get("last_metrics", {}))
    logger = RunLogger(run_dir, tensorboard=True, resume_step=start_step) if dinfo.is_main else None

    def checkpoint(step: int, elapsed: float) -> None:
        rngs = [rng_state({"sampler": sampler.rng})]
        if dinfo.world_size > 1:
            gathered: list[Any] = [None] * dinfo.world_size
            dist.all_gather_object(gathered, rngs[0])
            rngs = gathered
        if dinfo.is_main:
            save_checkpoint(run_dir, step, {
                "agent": agent.state_dict(), "optimizers": agent.optimizer_state_dict(),
                "num_updates": agent.num_updates, "rng": rngs if dinfo.world_size > 1 else rngs[0],
                "accum": accum, "accum_n": accum_n, "elapsed": elapsed, "config": config_to_dict(cfg),
                "last_metrics": metrics,
            })

    # ---- the loop
    steps = cfg.train.steps
    end = steps if stop_after is None else min(steps, start_step + stop_after)
    bar = tqdm(total=steps, initial=start_step, desc="pretrain", unit="step", dynamic_ncols=True,
               disable=None if (progress and dinfo.is_main) else True)
    t0 = time.perf_counter()
    last_log_t, last_log_step = t0, start_step
    step = start_step
    stop_signal = 0  # the signal any rank caught, agreed over the ranks after every step
    with StopRequest("pretraining") as stop:  # SIGINT/SIGTERM: checkpoint, then leave the loop
        try:
            while step < end:
                batch = sampler.sample(cfg.train.batch_size, ks=ks)  # Alg. 3 line 3: goal-relabelled batch
                out = agent.pretrain_update(batch)  # Alg. 3 lines 4-8: Eq. 5, Eq. 6 (k = h and k = 1), Polyak
                step += 1
                for k, v in out.items():
                    accum[k] = accum.get(k, 0.0) + v
                    accum_n[k] = accum_n.get(k, 0) + 1
                bar.update(1)
                if step % cfg.train.log_every == 0 or step == end:
                    now = time.perf_counter()
                    metrics = {k: v / accum_n[k] for k, v in accum.items()}
                    metrics["steps_per_s"] = (step - last_log_step) / max(now - last_log_t, 1e-9)
                    metrics["samples_per_s"] = metrics["steps_per_s"] * cfg.train.batch_size * dinfo.world_size
                    last_log_t, last_log_step = now, step
                    accum, accum_n = {}, {}
                    if logger is not None:
                        logger.log(step, metrics)
                    bar.set_postfix_str(format_metrics(metrics, BAR_KEYS + ["steps_per_s"]))
                stop_signal = _agreed_stop_signal(stop, dinfo.world_size, device) if step < steps else 0
                if step < steps and (step % cfg.train.checkpoint_every == 0 or stop_signal):
                    checkpoint(step, elapsed_before + time.perf_counter() - t0)  # a stop loses nothing
                if stop_signal:
                    break
        finally:
            bar.close()
            if logger is not None:
                logger.close()

    elapsed = elapsed_before + time.perf_counter() - t0
    summary = {"steps": step, "finished": step >= steps, "seconds": round(elapsed, 2),
               "last_metrics": metrics, "dataset": str(dataset.root), "world_size": dinfo.world_size}
    if stop_signal:
        summary["stopped_by"] = signal.Signals(stop_signal).name
    if dinfo.world_size > 1:
        summary["replica_max_abs_diff"] = replica_divergence(agent)
    if step >= steps:
        checkpoint(step, elapsed)
        if dinfo.is_main:
            save_model(agent, cfg, run_dir / MODEL_FILE)
            atomic_write_json(run_dir / SUMMARY_FILE, summary)
    if dinfo.world_size > 1:
        dist.barrier()
    return summary


def check_finite_settings(cfg: PretrainConfig) -> None:
    """Refuse a NaN or infinite number anywhere in the config (one line naming the key), before anything runs."""
    for section, values in config_to_dict(cfg).items():
        for key, value in (values.items() if isinstance(values, dict) else ()):
            items = value if isinstance(value, list) else [value]
            if any(isinstance(v, float) and not math.isfinite(v) for v in items):
                raise UserError(f"{section}.{key}={value}: not a finite number; fix it in the config or --set")


def _agreed_stop_signal(stop: StopRequest, world_size: int, device: torch.device) -> int:
    """The stop signal any rank caught, 0 for none: every rank leaves the loop at the same step and
    reports the same signal, also a rank that did not catch it itself."""
    signum = stop.signal or 0
    if world_size > 1:
        t = torch.tensor([float(signum)], device=device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        signum = int(t.item())
    return signum


def save_model(agent: MSCPAgent, cfg: PretrainConfig, path: Path) -> None:
    """Weights and the config that built them (what eval, online and viz load)."""
    save_torch_file(plain_data({"agent": agent.state_dict(), "config": config_to_dict(cfg),
                                "obs_shape": list(agent.obs_shape)}, str(path)), path)


def load_pretrained(run_dir: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[MSCPAgent, PretrainConfig]:
    """The agent of a finished pretraining run (``model.pt``), or of its latest checkpoint."""
    path, blob = load_final_or_latest(run_dir, MODEL_FILE, "pretraining", map_location=device)
    cfg = config_from_dict(blob["config"], source=str(path))
    obs_shape = blob.get("obs_shape") or training_observations(open_dataset(cfg.data.path), cfg.data.observations).shape[1:]
    agent = MSCPAgent(obs_shape, cfg.network, cfg.agent, device=device)
    agent.load_state_dict(blob["agent"])
    agent.eval()
    return agent, cfg


def _summary_line(summary: dict[str, Any]) -> str:
    m = summary.get("last_metrics", {})
    state = "finished" if summary["finished"] else "stopped"
    return f"pretraining {state} at step {summary['steps']} after {summary['seconds']:.1f} s; " + format_metrics(m, BAR_KEYS)


def cmd_pretrain(args) -> int:
    overrides = list(args.set or [])
    if args.dataset:
        overrides.append(f"data.path={args.dataset}")
    if args.resume and args.config is None:
        saved = Path(args.out) / CONFIG_FILE
        cfg = load_config(saved if saved.exists() else None, overrides)
    else:
        cfg = load_config(args.config, overrides)
    try:
        summary = pretrain(cfg, args.out, resume=args.resume, progress=not args.quiet, verify=not args.no_verify)
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
        raise UserError(f"{exc.filename or args.out}: no space left on the device; free some space and continue with "
                        f"vision-mscp pretrain --out {args.out} --resume (the last checkpoint is intact)") from None
    main_rank = int(os.environ.get("RANK", "0")) == 0
    if summary.get("already_finished"):
        if main_rank:
            print(f"{args.out}: pretraining already finished at step {summary['steps']}; nothing to do (to train "
                  f"further, resume with --set train.steps=N, N > {summary['steps']})")
        return 0
    if main_rank:
        print(_summary_line(summary))
        print(json.dumps({k: v for k, v in summary.items() if k != "last_metrics"}))
    return stopped_exit_status(summary, f"step {summary['steps']}", f"vision-mscp pretrain --out {args.out} --resume",
                               announce=main_rank)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "pretrain",
        help="pretrain V, the fast and the slow SCP on a passive dataset (Algorithm 3)",
        description=(
            "Pretrain MSCP on frames only: the GCAF-IQL value V(s, g) over a 10-d goal representation "
            "(Eq. 5), and the fast (k = 1) and slow (k = h) state-centric planners by AWR (Eq. 6). "
            "Writes config.yaml, metrics.csv, TensorBoard logs, checkpoints and model.pt under --out. "
            "Multi-GPU/CPU: torchrun --nproc_per_node K -m vision_mscp pretrain ..."
        ),
    )
    p.add_argument("--config", help="YAML config (see configs/); keys not given keep their defaults")
    p.add_argument("--dataset", help="passive dataset directory (sets data.path)")
    p.add_argument("--out", required=True, metavar="RUN", help="run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN from its last checkpoint")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key, e.g. train.steps=1000")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the sha256 check of the dataset's files (sizes, shapes and episodes are still checked)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_pretrain)


