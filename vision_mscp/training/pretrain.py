"""MSCP pretraining on a passive dataset (paper Algorithm 3). :meth:`PretrainRun.step` is one step:

    sample a goal-relabelled batch -> agent.pretrain_update (Eq. 5 value, Eq. 6 SCPs, Polyak)

and :func:`vision_mscp.training.loop.run_loop` (shared with the online phase) logs and checkpoints
on the schedule and stops on a signal.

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

import math
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.atomic import atomic_write_json
from vision_mscp.config import RunConfig, config_from_dict, config_to_dict, save_config
from vision_mscp.data import GoalSampler, open_dataset
from vision_mscp.data.sampler import passive_goal_sampler
from vision_mscp.errors import UserError
from vision_mscp.nets.encoders import central_crop_origin
from vision_mscp.runtime import resolve_device, seed_everything, set_cpu_threads
from vision_mscp.training.checkpoint import (
    check_run_dir,
    finished_run_summary,
    latest_checkpoint,
    load_checkpoint,
    load_final_or_latest,
    load_weights,
    plain_data,
    rng_state,
    save_checkpoint,
    save_torch_file,
    set_rng_state,
)
from vision_mscp.training.logger import RunLogger, format_metrics
from vision_mscp.training.loop import LoopSchedule, run_loop
from vision_mscp.training.stop import StopRequest

CONFIG_FILE = "config.yaml"
MODEL_FILE = "model.pt"
SUMMARY_FILE = "summary.json"
BAR_KEYS = ["value_loss", "slow_scp_loss", "fast_scp_loss", "goal_rep_std"]
#: a planner whose encoder's features spread less than this over a batch (``{slow,fast}_feature_std``) gives every
#: (g, s) nearly the same features: its subgoals no longer depend on where the agent is (a trained one: 0.2-0.6)
COLLAPSED_FEATURE_STD = 0.01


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


def share_changing_outside_crop(frames, crop: int, max_frames: int = 2048, tolerance: int = 24) -> float:
    """The share of up to ``max_frames`` evenly spaced frames whose pixels outside the central ``crop`` x ``crop``
    (where ``network.frame_crop`` cuts, :class:`~vision_mscp.nets.encoders.ImpalaCNN`) differ from the first frame's
    by more than ``tolerance`` (of 255, in some channel: a video codec's noise stays below it).

    0 when the crop keeps everything that changes, as it should; ``frames`` is (N, H, W, C), crops larger than
    the frame count as keeping it all (building the network refuses them)."""
    n, h, w = frames.shape[:3]
    if crop <= 0 or crop >= min(h, w) or n == 0:
        return 0.0
    top, left = central_crop_origin(h, w, crop)
    outside = np.ones((h, w), dtype=bool)
    outside[top : top + crop, left : left + crop] = False
    picked = np.linspace(0, n - 1, min(n, max_frames)).astype(np.int64)
    first = np.asarray(frames[picked[0]])[outside].astype(np.int16)
    changed = 0
    for chunk in np.array_split(picked, max(1, len(picked) // 128)):  # 128 frames in memory at a time
        border = np.asarray(frames[chunk])[:, outside].astype(np.int16)
        changed += int(np.any(np.abs(border - first) > tolerance, axis=(1, 2)).sum())
    return changed / len(picked)


def replica_divergence(model: torch.nn.Module) -> float:
    """Largest absolute difference between this rank's parameters and rank 0's, over all ranks."""
    flat = torch.cat([p.detach().reshape(-1).float() for p in model.parameters()])
    ref = flat.clone()
    dist.broadcast(ref, src=0)
    diff = (flat - ref).abs().max().reshape(1)
    dist.all_reduce(diff, op=dist.ReduceOp.MAX)
    return float(diff.item())


def pretrain(
    cfg: RunConfig,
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
    set_cpu_threads(cfg.train.threads)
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
    if cfg.data.augment == "d4" and observations.shape[1] != observations.shape[2]:
        raise UserError(f"{dataset.root}: data.augment=d4 turns square frames, and these are "
                        f"{observations.shape[1]}x{observations.shape[2]}; set data.augment=none")
    if cfg.network.frame_crop and observations.ndim == 4 and dinfo.is_main:
        share = share_changing_outside_crop(observations, cfg.network.frame_crop)
        if share > 0:
            print(f"warning: network.frame_crop={cfg.network.frame_crop} hides pixels that change in {dataset.root} "
                  f"({share:.0%} of the frames checked differ from the first outside the central "
                  f"{cfg.network.frame_crop}x{cfg.network.frame_crop}); the networks will not see them. For frames "
                  "collected at another size, set the crop to that size's (or 0)", file=sys.stderr)
    try:
        sampler = passive_goal_sampler(observations, dataset.episodes, cfg, seed=cfg.train.seed * 1000 + dinfo.rank,
                                       with_previous=cfg.agent.next_frame_coef > 0, augment=cfg.data.augment)
    except ValueError as exc:
        raise UserError(f"{dataset.root}: {exc}; pretraining needs episodes of two frames or more") from None
    if sampler.frame_graph is not None and progress and dinfo.is_main:
        g = sampler.frame_graph.summary()
        print(f"frame graph: {g['frames']:,} frames are {g['states']:,} states in {g['components']:,} components "
              f"(the largest {g['largest_component_states']:,} states; {g['seconds']:.1f} s)", file=sys.stderr)
    try:
        agent = MSCPAgent.from_config(cfg, observations.shape[1:], device=device)
    except ValueError as exc:
        raise UserError(f"the run's settings cannot build the agent ({exc}); fix the config or --set") from None
    if dinfo.world_size > 1:
        agent.grad_sync = allreduce_mean_gradients
    if dinfo.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, run_dir / CONFIG_FILE)
    if dinfo.world_size > 1:
        dist.barrier()

    # ---- resume, then the loop (vision_mscp.training.loop: log, checkpoint and stop schedule)
    run = PretrainRun(cfg, run_dir, agent, sampler, dinfo, device)
    ckpt_path = latest_checkpoint(run_dir) if resume else None
    if ckpt_path is not None:
        run.restore(ckpt_path)
    run.logger = RunLogger(run_dir, tensorboard=True, resume_step=run.step_count) if dinfo.is_main else None
    steps = cfg.train.steps
    end = steps if stop_after is None else min(steps, run.step_count + stop_after)
    try:
        result = run_loop(run, LoopSchedule(log_every=cfg.train.log_every, checkpoint_every=cfg.train.checkpoint_every),
                          what="pretraining", desc="pretrain", done=run.step_count, end=end, total=steps,
                          elapsed_before=run.elapsed_before, progress=progress and dinfo.is_main)
    finally:
        if run.logger is not None:
            run.logger.close()

    step, elapsed = run.step_count, result.elapsed
    summary = {"steps": step, "finished": step >= steps, "seconds": round(elapsed, 2),
               "last_metrics": run.metrics, "dataset": str(dataset.root), "world_size": dinfo.world_size}
    if sampler.frame_graph is not None:
        summary["frame_graph"] = sampler.frame_graph.summary()
    if result.stop_signal:
        summary["stopped_by"] = signal.Signals(result.stop_signal).name
    if dinfo.world_size > 1:
        summary["replica_max_abs_diff"] = replica_divergence(agent)
    if step >= steps:
        run.checkpoint(elapsed)
        if dinfo.is_main:
            save_model(agent, cfg, run_dir / MODEL_FILE)
            atomic_write_json(run_dir / SUMMARY_FILE, summary)
    if dinfo.world_size > 1:
        dist.barrier()
    return summary


class PretrainRun:
    """Algorithm 3's loop body and its bookkeeping, for :func:`~vision_mscp.training.loop.run_loop`."""

    def __init__(self, cfg: RunConfig, run_dir: Path, agent: MSCPAgent, sampler: GoalSampler,
                 dinfo: DistInfo, device: torch.device) -> None:
        self.cfg, self.run_dir, self.agent, self.sampler, self.dinfo, self.device = (
            cfg, run_dir, agent, sampler, dinfo, device)
        self.ks = agent.target_offsets
        self.step_count = 0
        self.elapsed_before = 0.0  # seconds of the earlier calls (a resumed run's)
        # per-figure sums and counts since the last log row (SCP figures come every agent.scp_update_every steps)
        self.accum: dict[str, float] = {}
        self.accum_n: dict[str, int] = {}
        self.metrics: dict[str, float] = {}  # the last log row's figures
        self._last_log_step = 0
        self.logger: RunLogger | None = None
        self.collapse_warned: set[str] = set()

    def restore(self, ckpt_path: Path) -> None:
        """Networks, optimisers, RNGs, the step and the figures since the last log row, from a checkpoint."""
        ckpt = load_checkpoint(ckpt_path, map_location=self.device)
        load_weights(self.agent, ckpt["agent"], ckpt_path)
        self.agent.load_optimizer_state_dict(ckpt["optimizers"])
        self.agent.num_updates = ckpt.get("num_updates", ckpt["step"])
        rng = ckpt["rng"][self.dinfo.rank] if isinstance(ckpt["rng"], list) else ckpt["rng"]
        set_rng_state(rng, {"sampler": self.sampler.rng})
        self.step_count = self._last_log_step = int(ckpt["step"])
        self.accum, self.accum_n = ckpt.get("accum", {}), ckpt.get("accum_n", {})
        if isinstance(self.accum_n, int):  # checkpoints of before per-figure counts
            self.accum_n = dict.fromkeys(self.accum, self.accum_n)
        self.elapsed_before = float(ckpt.get("elapsed", 0.0))
        self.metrics = dict(ckpt.get("last_metrics", {}))

    def step(self) -> None:
        batch = self.sampler.sample(self.cfg.train.batch_size, ks=self.ks)  # Alg. 3 line 3: goal-relabelled batch
        out = self.agent.pretrain_update(batch)  # Alg. 3 lines 4-8: Eq. 5, Eq. 6 (k = h and k = 1), Polyak
        self.step_count += 1
        for k, v in out.items():
            self.accum[k] = self.accum.get(k, 0.0) + v
            self.accum_n[k] = self.accum_n.get(k, 0) + 1

    def log(self, seconds: float) -> str:
        """A metrics.csv row (rank 0): the mean of each figure since the last row, and the throughput."""
        metrics = {k: v / self.accum_n[k] for k, v in self.accum.items()}
        metrics["steps_per_s"] = (self.step_count - self._last_log_step) / max(seconds, 1e-9)
        metrics["samples_per_s"] = metrics["steps_per_s"] * self.cfg.train.batch_size * self.dinfo.world_size
        self._last_log_step = self.step_count
        self.accum, self.accum_n = {}, {}
        self.metrics = metrics
        if self.logger is not None:
            self.logger.log(self.step_count, metrics)
        self.warn_collapsed_planners(metrics)
        return format_metrics(metrics, BAR_KEYS + ["steps_per_s"])

    def warn_collapsed_planners(self, metrics: dict[str, float]) -> None:
        """One warning a run for each SCP whose encoder's features have stopped depending on (g, s)."""
        for name in ("slow", "fast"):
            spread = metrics.get(f"{name}_feature_std")
            if spread is None or spread >= COLLAPSED_FEATURE_STD or name in self.collapse_warned:
                continue
            self.collapse_warned.add(name)
            if self.dinfo.is_main:
                print(f"warning: step {self.step_count}: the {name} SCP's encoder gives every (g, s) nearly the same "
                      f"features ({name}_feature_std {spread:.4f}), so its subgoals no longer depend on the state and "
                      "it may not recover; start again with a later agent.scp_start_step (after goal_rep_std has risen "
                      f"near 1) or a lower {'agent.fast_scp_lr' if name == 'fast' else 'agent.scp_lr'}",
                      file=sys.stderr)

    def evaluate(self) -> str:  # pretraining has no learning-curve evaluation (eval-pretrain scores a run)
        return ""

    def checkpoint(self, elapsed: float) -> None:
        """Every rank's RNG state is gathered; rank 0 writes the checkpoint."""
        dinfo = self.dinfo
        rngs = [rng_state({"sampler": self.sampler.rng})]
        if dinfo.world_size > 1:
            gathered: list[Any] = [None] * dinfo.world_size
            dist.all_gather_object(gathered, rngs[0])
            rngs = gathered
        if dinfo.is_main:
            save_checkpoint(self.run_dir, self.step_count, {
                "agent": self.agent.state_dict(), "optimizers": self.agent.optimizer_state_dict(),
                "num_updates": self.agent.num_updates, "rng": rngs if dinfo.world_size > 1 else rngs[0],
                "accum": self.accum, "accum_n": self.accum_n, "elapsed": elapsed, "config": config_to_dict(self.cfg),
                "last_metrics": self.metrics,
            })

    def stop_signal(self, stop: StopRequest, last_unit: bool) -> int:
        """The signal any rank caught (agreed over the ranks after every step); none after the last step."""
        return 0 if last_unit else _agreed_stop_signal(stop, self.dinfo.world_size, self.device)

    def out_of_time(self, elapsed: float) -> bool:  # pretraining runs train.steps, with no time budget
        return False


def check_finite_settings(cfg: RunConfig) -> None:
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


def save_model(agent: MSCPAgent, cfg: RunConfig, path: Path) -> None:
    """Weights and the config that built them (what eval, online and viz load)."""
    save_torch_file(plain_data({"agent": agent.state_dict(), "config": config_to_dict(cfg),
                                "obs_shape": list(agent.obs_shape)}, str(path)), path)


def load_pretrained(run_dir: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[MSCPAgent, RunConfig]:
    """The agent of a finished pretraining run (``model.pt``), or of its latest checkpoint."""
    path, blob = load_final_or_latest(run_dir, MODEL_FILE, "pretraining", map_location=device)
    cfg = config_from_dict(blob["config"], source=str(path))
    obs_shape = blob.get("obs_shape") or training_observations(open_dataset(cfg.data.path), cfg.data.observations).shape[1:]
    agent = MSCPAgent(obs_shape, cfg.network, cfg.agent, device=device)
    load_weights(agent, blob["agent"], path)
    agent.eval()
    return agent, cfg
