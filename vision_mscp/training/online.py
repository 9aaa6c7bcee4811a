"""MSCP's online phase (paper Algorithm 2). :meth:`OnlineRun.step` is one round, top to bottom:

    act (random warm-up, then slow SCP subgoal + pi_l at the exploration temperature) -> env step
    -> replay insertion -> update_ratio gradient steps (online + offline batches)

and :func:`vision_mscp.training.loop.run_loop` (shared with pretraining) logs, evaluates and
checkpoints on the schedule, and stops on a signal or at online.max_seconds.

``vision-mscp online --config configs/NAME.yaml --run RUN --out RUN2 [--resume] [--set k=v]``

The run's config is the pretrained run's (network, data, agent), with the online YAML and ``--set``
on top; the network must stay the pretrained one. ``online.method`` picks the method preset
(``vision_mscp.agents.presets``): every method runs this same loop. ``online_only`` needs no
``--run`` (given one, it only borrows its config); ``oracle_hiql`` reads the dataset's true
actions and never steps the env (its clock of env steps only paces updates and evaluations).

The run directory holds ``config.yaml``, ``online_run.json`` (the pretrained run used),
``metrics.csv`` (training), ``eval.csv`` (the learning curve: success per split every
``online.eval_every`` env steps), ``tb/`` (TensorBoard), ``checkpoints/`` and, at the end,
``model.pt`` and ``summary.json`` (with the final evaluation).

Resume (``--resume``) restores networks, optimisers, every RNG, the loop counters, the maze
vector env's full state and the replay buffer (saved beside each checkpoint), so an interrupted
and resumed maze run equals the uninterrupted one. Two documented exceptions: with
``online.save_replay=false`` the replay restarts empty and refills; MuJoCo vector envs cannot be
saved, so their running episodes restart (the replay is kept).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.agents.online import ActionSpec, OnlineMSCP
from vision_mscp.agents.presets import method_spec, update_mode
from vision_mscp.atomic import atomic_output_file, atomic_write_json
from vision_mscp.config import RunConfig, config_from_dict, config_to_dict, deep_merge, save_config
from vision_mscp.config_files import read_yaml
from vision_mscp.data import GoalSampler, open_dataset
from vision_mscp.data.latent_replay import LatentReplay, future_goal_index
from vision_mscp.data.replay import ReplayBuffer
from vision_mscp.data.sampler import passive_goal_sampler
from vision_mscp.errors import UserError
from vision_mscp.runtime import resolve_device, seed_everything, set_cpu_threads
from vision_mscp.training.checkpoint import (
    CHECKPOINT_DIR,
    check_run_dir,
    finished_run_summary,
    latest_checkpoint,
    load_checkpoint,
    load_final_or_latest,
    load_weights,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from vision_mscp.training.evaluate import evaluate_agent, random_moves
from vision_mscp.training.logger import RunLogger, format_metrics
from vision_mscp.training.loop import LoopResult, LoopSchedule, run_loop
from vision_mscp.training.pretrain import MODEL_FILE as PRETRAIN_MODEL_FILE
from vision_mscp.training.pretrain import training_observations
from vision_mscp.training.rollout import (
    VectorRollout,
    probe_state_shape,
    single_action_space,
)
from vision_mscp.training.stop import StopRequest

CONFIG_FILE = "config.yaml"
RUN_INFO_FILE = "online_run.json"
MODEL_FILE = "model.pt"
SUMMARY_FILE = "summary.json"
REPLAY_PREFIX = "replay_"
LATENT_PREFIX = "latents_"
PAIRS_PREFIX = "inverse_pairs_"  # online.passive_actions: q's online training pairs
BAR_KEYS = ["policy_loss", "value_loss", "adv_low_mean", "adv_fast_mean"]


# ----------------------------------------------------------------------------- configuration


def _read_yaml(path: str | os.PathLike | None) -> dict[str, Any]:
    if path is None:
        return {}
    data = read_yaml(path)
    if data is not None and not isinstance(data, dict):
        raise UserError(f"{path}: the top level must be a mapping of sections")
    return data or {}


def _pretrained_blob(run_dir: str | os.PathLike, device: str | torch.device = "cpu") -> dict[str, Any]:
    return load_final_or_latest(run_dir, PRETRAIN_MODEL_FILE, "pretraining", map_location=device)[1]


def build_online_config(
    config_path: str | os.PathLike | None, pretrained: str | os.PathLike | None, overrides: list[str] | tuple = ()
) -> RunConfig:
    """The online run's config: the pretrained run's config, then the YAML, then ``--set``.

    The network is the pretrained model's: a YAML or override that changes it is a UserError.
    """
    top = _read_yaml(config_path)
    source = str(config_path) if config_path else "online config"
    if pretrained is None:
        return config_from_dict(top, overrides, source=source)
    base = _pretrained_blob(pretrained)["config"]
    base_cfg = config_from_dict(base, source=f"{pretrained}")
    cfg = config_from_dict(deep_merge(base, top), overrides, source=source)
    want, got = config_to_dict(base_cfg)["network"], config_to_dict(cfg)["network"]
    diff = [k for k in want if want[k] != got[k]]
    if diff:
        raise UserError(
            f"{source}: network.{diff[0]} ({got[diff[0]]}) differs from the pretrained model's ({want[diff[0]]}); "
            "the network is fixed by --run (the pretrained run): remove the key or match it"
        )
    if cfg.data.observations != base_cfg.data.observations:
        raise UserError(f"{source}: data.observations must stay {base_cfg.data.observations!r} (the pretrained model's)")
    return cfg


# ----------------------------------------------------------------------------- agent and data


def _observation_shape(cfg: RunConfig, blob: dict[str, Any] | None) -> tuple[int, ...]:
    if blob is not None and blob.get("obs_shape"):
        shape = tuple(int(d) for d in blob["obs_shape"])
    elif cfg.data.path:
        shape = tuple(training_observations(open_dataset(cfg.data.path), cfg.data.observations).shape[1:])
    elif cfg.data.observations == "state":
        shape = probe_state_shape(cfg)
    else:
        side = cfg.online.frame_size or 64
        shape = (side, side, 3)
    if len(shape) == 3 and cfg.online.frame_size and shape[0] != cfg.online.frame_size:
        raise UserError(f"online.frame_size={cfg.online.frame_size}, but the agent sees {shape[0]}x{shape[1]} frames")
    return shape


def build_agent(
    cfg: RunConfig, obs_shape: tuple[int, ...], actions: ActionSpec, device: torch.device,
    pretrained_state: dict[str, torch.Tensor] | None, pretrained_source: str | os.PathLike = "the pretrained run",
) -> OnlineMSCP:
    """The online learner of the run's method, on the pretrained weights (when the method uses them).

    ``pretrained_source`` names the weights' run in the error when they do not fit the config's networks.
    """
    spec = method_spec(cfg.online.method)
    base = MSCPAgent(obs_shape, cfg.network, cfg.agent, device=device, amp=cfg.train.amp,
                     cpu_bf16=cfg.train.cpu_bf16, seed=cfg.train.seed)
    if spec.use_pretrained and pretrained_state is not None:
        load_weights(base, pretrained_state, pretrained_source)
    return OnlineMSCP(base, actions, spec, cfg.online, seed=cfg.train.seed + 1)


def save_online_model(agent: OnlineMSCP, cfg: RunConfig, path: Path) -> None:
    """Weights, config, observation shape and action space: what evaluate and viz load."""
    with atomic_output_file(path) as tmp:
        torch.save({"agent": agent.state_dict(), "config": config_to_dict(cfg),
                    "obs_shape": list(agent.base.obs_shape), "action_spec": agent.action_spec.to_dict()}, tmp)


def load_online(run_dir: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[OnlineMSCP, RunConfig]:
    """The agent of an online run (``model.pt``, else its latest checkpoint) and the run's config."""
    path, blob = load_final_or_latest(run_dir, MODEL_FILE, "online", map_location=device)
    if "action_spec" not in blob:
        raise UserError(f"{path}: not an online run (no action space recorded); evaluate runs of vision-mscp online")
    cfg = config_from_dict(blob["config"], source=str(path))
    base = MSCPAgent(blob["obs_shape"], cfg.network, cfg.agent, device=device)
    agent = OnlineMSCP(base, ActionSpec.from_dict(blob["action_spec"]), method_spec(cfg.online.method), cfg.online)
    load_weights(agent, blob["agent"], path)
    agent.eval()
    return agent, cfg


# ----------------------------------------------------------------------------- the loop


@dataclass
class OnlineLoopState:
    """The online loop's counters: what a checkpoint saves as ``loop`` and a resume continues from."""

    round: int = 0
    """Rounds done; a round is one env step of every worker, then the updates the update ratio asks for."""
    env_steps: int = 0
    """Env steps over all workers (round * num_envs)."""
    grad_steps: int = 0
    """Gradient steps done."""
    grad_due: float = 0.0
    """Gradient steps owed: the update ratio accumulates here each round, a step pays 1."""
    accum: dict[str, float] = field(default_factory=dict)
    """Sums of the update figures since the last log row."""
    accum_n: int = 0
    """Updates summed in ``accum``."""
    episodes: int = 0
    """Training episodes finished."""
    recent_success: deque = field(default_factory=lambda: deque(maxlen=100))
    """Success of the last 100 training episodes."""
    recent_length: deque = field(default_factory=lambda: deque(maxlen=100))
    """Lengths of the last 100 training episodes."""
    last_eval: dict[str, Any] | None = None
    """The last learning-curve evaluation: env_steps and results."""
    elapsed: float = 0.0
    """Seconds of the earlier calls (a resumed run's)."""
    eval_seconds: float = 0.0
    """Seconds spent in evaluations, which online.max_seconds leaves out."""
    out_of_time: bool = False
    """True once online.max_seconds ended the run."""
    passive_labelled_at: int = -1
    """online.passive_actions: env steps at the last labelling of the passive rows (-1: not labelled yet)."""
    inverse_dynamics_steps: int = 0
    """online.passive_actions: gradient steps of the inverse-dynamics model q so far."""

    def to_dict(self, elapsed: float) -> dict[str, Any]:
        """The checkpoint's ``loop`` entry, with the run's seconds so far."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["recent_success"], d["recent_length"] = list(self.recent_success), list(self.recent_length)
        d["elapsed"] = elapsed
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OnlineLoopState:
        """The state a checkpoint's ``loop`` entry saved."""
        st = cls(**{f.name: d[f.name] for f in fields(cls) if f.name in d})
        st.recent_success, st.recent_length = deque(st.recent_success, maxlen=100), deque(st.recent_length, maxlen=100)
        return st


class OnlineRun:
    """One online run's pieces and Algorithm 2's loop body, for :func:`~vision_mscp.training.loop.run_loop`."""

    def __init__(self, cfg: RunConfig, run_dir: Path, agent: OnlineMSCP, action_space: Any,
                 env: VectorRollout | None, replay: ReplayBuffer, latent: LatentReplay | None,
                 offline_sampler: GoalSampler | None, offline_actions: np.ndarray | None,
                 passive: PassiveRows | None = None) -> None:
        self.cfg, self.o, self.run_dir, self.agent = cfg, cfg.online, run_dir, agent
        self.action_space, self.env, self.replay, self.latent = action_space, env, replay, latent
        self.passive = passive  # online.passive_actions: the passive dataset's latent rows and q's training pairs
        self.metrics_q: dict[str, float] = {}  # q's last step, logged beside the latent update's figures
        self.offline_sampler, self.offline_actions = offline_sampler, offline_actions
        self.spec = method_spec(cfg.online.method)
        self.ks = agent.base.target_offsets
        self.total_rounds = math.ceil(self.o.env_steps / self.o.num_envs)
        self.act_rng = np.random.default_rng([cfg.train.seed, 101])  # warm-up actions
        self.named_rngs = {"warmup_actions": self.act_rng}
        if offline_sampler is not None:
            self.named_rngs["offline_sampler"] = offline_sampler.rng
        if passive is not None:
            self.named_rngs["passive_rows"] = passive.rows.rng  # q's pairs keep their RNG with their own save
        self.st = OnlineLoopState()
        self.env_restored = False  # a checkpoint restored the workers' running episodes
        self.metrics: dict[str, float] = {}  # the last log row's figures
        self._last_env = self._last_grad = 0  # counters at the last log row
        self.logger: RunLogger | None = None
        self.eval_logger: RunLogger | None = None

    def cache_latents(self, frames: np.ndarray, actions: np.ndarray) -> None:
        """online.update=latent: a finished episode's inputs of Eqs. 11-12 enter the latent replay."""
        k = self.o.latent_goals  # K goals a transition from its future, drawn with the replay's saved RNG
        rows = self.agent.episode_latents(frames, future_goal_index(len(frames) - 1, k, self.latent.rng))
        rows["actions"] = np.tile(actions[:-1], (max(k, 1),) + (1,) * (np.ndim(actions) - 1))
        self.latent.add_episode(rows)
        if self.passive is not None:  # q's training pairs
            self.passive.pairs.add_episode({"obs": frames[:-1], "next_obs": frames[1:], "actions": actions[:-1]})

    def restore(self, ckpt_path: Path) -> None:
        """Networks, optimisers, RNGs, counters, replay and the maze env's state from a checkpoint."""
        o, run_dir = self.o, self.run_dir
        ckpt = load_checkpoint(ckpt_path, map_location=self.agent.device)
        load_weights(self.agent, ckpt["agent"], ckpt_path)
        self.agent.load_optimizer_state_dict(ckpt["optimizers"])
        self.agent.num_updates = ckpt["num_updates"]
        set_rng_state(ckpt["rng"], self.named_rngs)
        self.st = OnlineLoopState.from_dict(ckpt["loop"])
        replay_dir = run_dir / CHECKPOINT_DIR / ckpt["replay_dir"] if ckpt.get("replay_dir") else None
        if replay_dir is not None and replay_dir.is_dir():
            self.replay = ReplayBuffer.load(replay_dir)
            if self.latent is not None:
                self.replay.on_commit = self.cache_latents
                self.latent = LatentReplay.load(run_dir / CHECKPOINT_DIR / ckpt["latent_dir"])
            if self.passive is not None and ckpt.get("pairs_dir"):
                self.passive.pairs = LatentReplay.load(run_dir / CHECKPOINT_DIR / ckpt["pairs_dir"])
        if self.passive is not None and ckpt.get("passive_labels") is not None:
            self.passive.set_labels(torch.as_tensor(ckpt["passive_labels"]).numpy())
        if self.env is not None and ckpt.get("env_state") is not None:
            self.env.set_state(ckpt["env_state"], source=ckpt_path)
            self.env_restored = True
        if self.env is not None and self.replay.num_envs != o.num_envs:
            raise UserError(f"{ckpt_path}: saved with {self.replay.num_envs} workers, the config has {o.num_envs}")

    def begin(self) -> None:
        """Start the workers' episodes (unless a checkpoint restored them) and open the logs."""
        env, st = self.env, self.st
        if env is not None and not self.env_restored:
            obs0, _ = env.reset(seed=self.cfg.train.seed * 7919 + 1 + st.round)
            self.replay.begin(obs0)  # a resumed MuJoCo run restarts its running episodes here
        elif env is not None and not self.replay.staging_started:
            self.replay.begin(env.current[0])  # replay not saved (save_replay=false): refill from the current frames
        self.logger = RunLogger(self.run_dir, "metrics", tensorboard=True, resume_step=st.env_steps)
        self.eval_logger = RunLogger(self.run_dir, "eval", tensorboard=True, resume_step=st.env_steps)

    # ---- the Phase of run_loop

    def step(self) -> None:
        """One round: every worker acts once (Alg. 2 lines 5-6), then the update ratio's gradient steps."""
        o, st, env, agent = self.o, self.st, self.env, self.agent
        n = o.num_envs
        # 1. act (line 5): random warm-up, then slow SCP + pi_l at the exploration temperature
        if env is not None:
            obs, goal = env.current
            if st.round < o.warmup_steps:
                actions = random_moves(self.cfg, self.action_space, self.act_rng, n)
            else:
                actions = agent.act(obs, goal, temperature=self.cfg.agent.exploration_temperature)
            res = env.step(actions)
            self.replay.add(actions, res.obs, res.done, res.final_obs)  # line 6
            for i in np.flatnonzero(res.done).tolist():
                st.recent_success.append(float(res.success[i]))
                st.recent_length.append(int(res.lengths[i]))
                st.episodes += 1
        st.round += 1
        st.env_steps += n
        # 2. update at the update ratio (lines 7-16), once past the warm-up and with replay data
        has_data = self.latent.num_transitions > 0 if self.latent is not None else self.replay.can_sample
        if env is None or (st.round > o.warmup_steps and has_data):
            st.grad_due += o.update_ratio
            while st.grad_due >= 1.0:
                self._accumulate(self._update())
                st.grad_due -= 1.0
                st.grad_steps += 1
            if self.passive is not None:
                self._inverse_dynamics_round()

    def _inverse_dynamics_round(self) -> None:
        """online.passive_actions: one step of q on online pairs, and the passive rows' labels when they are due."""
        o, st, passive = self.o, self.st, self.passive
        if passive.pairs.num_transitions == 0:
            return
        pairs = passive.pairs.sample(o.inverse_dynamics_batch)
        moved = changed(pairs["obs"], pairs["next_obs"], passive.tolerance)  # q learns moves: a still pair shows none
        if not moved.any():
            return
        pairs = {k: v[moved] for k, v in pairs.items()}
        self.metrics_q = self.agent.inverse_dynamics_update(pairs["obs"], pairs["next_obs"], pairs["actions"])
        st.inverse_dynamics_steps += 1
        # the first labelling once q has trained for a relabelling period's rounds, then one every period
        trained = st.inverse_dynamics_steps * o.num_envs >= o.passive_relabel_every
        if trained and (st.passive_labelled_at < 0 or st.env_steps - st.passive_labelled_at >= o.passive_relabel_every):
            passive.relabel(self.agent)
            st.passive_labelled_at = st.env_steps

    def _update(self) -> dict[str, float]:
        """One gradient step: MLP-only on cached latents (frozen trunk), or Algorithm 2's full update."""
        o = self.o
        if self.latent is not None:
            passive = None
            if self.passive is not None and self.st.passive_labelled_at >= 0:
                passive = self.passive.rows.sample(o.batch_size)
            out = self.agent.latent_update(self.latent.sample(o.batch_size), passive)
            return out if self.passive is None else {**out, **self.metrics_q}
        on_batch = on_actions = off_batch = off_actions = None
        if self.env is not None:
            on_batch, on_actions = self.replay.sample(o.batch_size, self.ks)  # line 8
        if self.offline_sampler is not None:
            off_batch = self.offline_sampler.sample(o.batch_size, self.ks)  # line 7
            if self.offline_actions is not None:
                off_actions = self.offline_actions[off_batch.idx]
        return self.agent.online_update(on_batch, off_batch, on_actions, off_actions)

    def _accumulate(self, out: dict[str, float]) -> None:
        for k, v in out.items():
            self.st.accum[k] = self.st.accum.get(k, 0.0) + v
        self.st.accum_n += 1

    def log(self, seconds: float) -> str:
        """A metrics.csv row: the mean update figures since the last row, throughput, rollout success."""
        st = self.st
        dt = max(seconds, 1e-9)
        metrics = {k: v / st.accum_n for k, v in st.accum.items()} if st.accum_n else {}
        metrics.update({
            "env_steps_per_s": (st.env_steps - self._last_env) / dt,
            "grad_steps_per_s": (st.grad_steps - self._last_grad) / dt,
            "grad_steps": st.grad_steps, "episodes": st.episodes,
            "replay_frames": self.replay.num_frames,
            "train_success_rate": float(np.mean(st.recent_success)) if st.recent_success else float("nan"),
            "train_episode_length": float(np.mean(st.recent_length)) if st.recent_length else float("nan"),
        })
        self._last_env, self._last_grad = st.env_steps, st.grad_steps
        st.accum, st.accum_n = {}, 0
        self.metrics = metrics
        self.logger.log(st.env_steps, metrics)
        return _bar_text(metrics, st)

    def evaluate(self) -> str:
        """A learning-curve point (eval.csv): greedy success on every split."""
        self.evaluate_greedy()
        return _bar_text(self.metrics, self.st)

    def evaluate_greedy(self) -> dict[str, Any]:
        """Greedy success per split, logged to eval.csv; its seconds count apart from online.max_seconds."""
        st = self.st
        t = time.perf_counter()
        results = evaluate_agent(self.agent, self.cfg)
        row = {f"{split}_{k}": (v if v is not None else float("nan")) for split, r in results.items()
               for k, v in r.items() if k in ("success_rate", "mean_success_length")}
        row["grad_steps"] = st.grad_steps
        row["eval_seconds"] = time.perf_counter() - t
        st.eval_seconds += row["eval_seconds"]
        self.eval_logger.log(st.env_steps, row)
        st.last_eval = {"env_steps": st.env_steps, "results": results}
        return results

    def checkpoint(self, elapsed: float) -> None:
        """Networks, optimisers, RNGs, counters, env state and (online.save_replay) the replays."""
        o, st, run_dir, agent, env = self.o, self.st, self.run_dir, self.agent, self.env
        name = latent_name = pairs_name = None
        if o.save_replay and self.spec.collect_online:
            name = f"{REPLAY_PREFIX}{st.env_steps:012d}"
            self.replay.save(run_dir / CHECKPOINT_DIR / name)
            if self.latent is not None:
                latent_name = f"{LATENT_PREFIX}{st.env_steps:012d}"
                self.latent.save(run_dir / CHECKPOINT_DIR / latent_name)
            if self.passive is not None:
                pairs_name = f"{PAIRS_PREFIX}{st.env_steps:012d}"
                self.passive.pairs.save(run_dir / CHECKPOINT_DIR / pairs_name)
        save_checkpoint(run_dir, st.env_steps, {
            "agent": agent.state_dict(), "optimizers": agent.optimizer_state_dict(),
            "num_updates": agent.num_updates, "rng": rng_state(self.named_rngs), "loop": st.to_dict(elapsed),
            "replay_dir": name, "latent_dir": latent_name, "env_state": env.get_state() if env is not None else None,
            "pairs_dir": pairs_name, "passive_labels": None if self.passive is None or self.passive.labels is None
            else torch.as_tensor(self.passive.labels),
            "config": config_to_dict(self.cfg), "obs_shape": list(agent.base.obs_shape),
            "action_spec": agent.action_spec.to_dict(),
        }, keep=1)
        for prefix, keep in ((REPLAY_PREFIX, name), (LATENT_PREFIX, latent_name), (PAIRS_PREFIX, pairs_name)):
            for old in (run_dir / CHECKPOINT_DIR).glob(f"{prefix}*"):
                if old.name != keep:
                    shutil.rmtree(old, ignore_errors=True)

    def stop_signal(self, stop: StopRequest, last_unit: bool) -> int:
        return stop.signal or 0

    def out_of_time(self, elapsed: float) -> bool:
        """online.max_seconds: the time budget (learning-curve evaluations excluded) ends the run."""
        return bool(self.o.max_seconds) and elapsed - self.st.eval_seconds >= self.o.max_seconds

    def run(self, progress: bool, stop_after: int | None) -> LoopResult:
        """The loop itself, from the state restored (or fresh) to the end or to ``stop_after`` more rounds."""
        st, o = self.st, self.o
        end = self.total_rounds if stop_after is None else min(self.total_rounds, st.round + stop_after)
        self._last_env, self._last_grad = st.env_steps, st.grad_steps
        schedule = LoopSchedule(log_every=o.log_every, checkpoint_every=o.checkpoint_every, eval_every=o.eval_every,
                                unit_size=o.num_envs)
        return run_loop(self, schedule, what=f"online {o.method}", desc=f"online {o.method}", done=st.round,
                        end=end, total=self.total_rounds, elapsed_before=st.elapsed, progress=progress)

    def finish(self, result: LoopResult, pretrained: str | os.PathLike | None) -> dict[str, Any]:
        """The final evaluations, checkpoint and model of a finished run, and the summary of any run."""
        st, o, cfg = self.st, self.o, self.cfg
        st.out_of_time = st.out_of_time or result.out_of_time
        elapsed = result.elapsed
        finished = st.round >= self.total_rounds or st.out_of_time
        summary: dict[str, Any] = {"method": o.method, "env_id": o.env_id, "env_steps": st.env_steps,
                                   "grad_steps": st.grad_steps, "finished": finished, "seconds": round(elapsed, 2),
                                   "pretrained": str(Path(pretrained).resolve()) if pretrained else None}
        if finished:
            summary["final_eval"] = self.evaluate_greedy()  # greedy, the protocol's; and the policy as it explores:
            summary["final_eval_sampled"] = evaluate_agent(self.agent, cfg, temperature=cfg.agent.exploration_temperature)
            if st.out_of_time:
                summary["ended_by"] = f"online.max_seconds={o.max_seconds:g}"  # a budget, not a signal: exit 0
            self.checkpoint(elapsed)
            save_online_model(self.agent, cfg, self.run_dir / MODEL_FILE)
        if result.stop_signal and not finished:
            summary["stopped_by"] = signal.Signals(result.stop_signal).name
        summary["last_metrics"] = self.metrics
        summary["env_steps_per_s"] = round(st.env_steps / max(elapsed, 1e-9), 2) if self.env is not None else 0.0
        summary["grad_steps_per_s"] = round(st.grad_steps / max(elapsed, 1e-9), 3)
        self.logger.close()
        self.eval_logger.close()
        if self.env is not None:
            self.env.close()
        if finished:
            atomic_write_json(self.run_dir / SUMMARY_FILE, summary)
        return summary


def online(
    cfg: RunConfig,
    run_dir: str | os.PathLike,
    pretrained: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Run (or resume) the online phase; returns the summary written to ``RUN/summary.json``.

    ``stop_after`` ends the loop after that many rounds in this call (tests use it to simulate an
    interruption); the checkpoint schedule is unchanged.
    """
    run_dir = Path(run_dir)
    cfg.validate()
    o = cfg.online
    spec = method_spec(o.method)
    if cfg.data.path:  # absolute, as pretraining stores it: the run must not depend on the start directory
        cfg.data.path = str(Path(cfg.data.path).resolve())
    check_run_dir(cfg, run_dir, resume, may_change="online.env_steps", config_file=CONFIG_FILE)
    done = finished_run_summary(run_dir, SUMMARY_FILE, MODEL_FILE, "env_steps", o.env_steps) if resume else None
    if done is not None:  # nothing to do: the run, its model and its summary stay as they are
        return {**done, "already_finished": True}
    info_path = run_dir / RUN_INFO_FILE
    if resume and pretrained is None and info_path.exists():
        pretrained = json.loads(info_path.read_text()).get("pretrained")
    if pretrained is None and spec.use_pretrained and spec.policy_data == "online":
        raise UserError(f"online.method={o.method} fine-tunes a pretrained agent: give --run RUN "
                        "(only online_only and oracle_hiql start without one)")

    run = build_online_run(cfg, run_dir, pretrained)  # agent, data, env, replay; every input checked
    if run.agent.value_goes_stale:
        print("warning: online.policy_goal_rep_grad=true moves phi, which V reads, and online.tune_value=false keeps V "
              "from following it, so V and the advantages drift from what was pretrained; set online.tune_value=true "
              "or online.policy_goal_rep_grad=false", file=sys.stderr)
    # only now is RUN2 written
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir / CONFIG_FILE)
    atomic_write_json(info_path, {"pretrained": str(Path(pretrained).resolve()) if pretrained else None,
                                  "method": o.method})
    ckpt_path = latest_checkpoint(run_dir) if resume else None
    if ckpt_path is not None:
        run.restore(ckpt_path)
    run.begin()
    result = run.run(progress, stop_after)
    return run.finish(result, pretrained)


def changed(obs: np.ndarray, next_obs: np.ndarray, tolerance: float) -> np.ndarray:
    """(n,) bool: transitions whose observation changed. Frames: some pixel differs by more than ``tolerance`` (0-255;
    ``data.frame_graph_tolerance``, which lets lossy video's noise through); state vectors: any entry differs."""
    a, b = np.asarray(obs), np.asarray(next_obs)
    if a.ndim == 4:
        return (np.abs(b.astype(np.int16) - a.astype(np.int16)) > tolerance).reshape(len(a), -1).any(axis=1)
    return np.any(b != a, axis=1)


def _chunks(idx: np.ndarray, size: int = 4096) -> list[np.ndarray]:
    """``idx`` in consecutive pieces of at most ``size`` (frames are read a piece at a time)."""
    return np.array_split(idx, max(1, -(-len(idx) // size)))


class PassiveRows:
    """online.passive_actions: the passive dataset's transitions as latent rows, their actions inferred by q.

    ``rows``: every passive transition where the observation changes (:func:`changed`; a still one shows no
    action) cached once by :meth:`~vision_mscp.agents.online.OnlineMSCP.episode_latents` with
    ``online.passive_goals`` goals from its future, plus ``actions`` (q's labels; ``row_transition``: each row's
    place in ``starts``); ``frames`` and
    ``starts``: the dataset's observations and the frame index of each transition's s_t; ``pairs``: the latest
    online transitions as (s_t, s_{t+1}, a_t), q's training data. The rows depend only on the frozen networks and
    the seed, so a resumed run computes the same ones; their labels and ``pairs`` are saved with the checkpoint.
    """

    def __init__(self, agent: OnlineMSCP, cfg: RunConfig, obs_shape: tuple[int, ...], seed: int) -> None:
        o = cfg.online
        if not cfg.data.path:
            raise UserError(f"online.passive_actions={o.passive_actions} reads the passive dataset: give "
                            "--set data.path=DIR")
        dataset = open_dataset(cfg.data.path)
        self.frames = training_observations(dataset, cfg.data.observations)
        if tuple(self.frames.shape[1:]) != obs_shape:
            raise UserError(f"{dataset.root}: observations {self.frames.shape[1:]} differ from the agent's {obs_shape}")
        spans = [(int(a), int(b)) for a, b in zip(dataset.episodes.starts, dataset.episodes.stops, strict=True)
                 if b - a > 1]
        if not spans:
            raise UserError(f"{dataset.root}: no episode of two or more frames for online.passive_actions to label")
        starts = np.concatenate([np.arange(a, b - 1) for a, b in spans])
        tol = cfg.data.frame_graph_tolerance
        self.tolerance = tol
        self.starts = starts[np.concatenate([changed(self.frames[t], self.frames[t + 1], tol) for t in _chunks(starts)])]
        if len(self.starts) == 0:
            raise UserError(f"{dataset.root}: no transition of the passive dataset changes the observation (beyond "
                            f"data.frame_graph_tolerance={tol}); online.passive_actions has nothing to label")
        place = np.full(len(self.frames), -1, np.int64)
        place[self.starts] = np.arange(len(self.starts))
        k, rng = o.passive_goals, np.random.default_rng([seed, 103])
        action_shape = () if agent.action_spec.kind == "discrete" else (agent.action_spec.n,)
        action_dtype = np.int64 if agent.action_spec.kind == "discrete" else np.float32
        self.rows = LatentReplay(len(self.starts) * max(k, 1), seed=seed * 1000 + 37)
        transition = []
        for a, b in spans:
            n = b - a - 1
            rows = agent.episode_latents(np.array(self.frames[a:b]), future_goal_index(n, k, rng))
            where = np.tile(place[a : b - 1], max(k, 1))  # each row's transition, -1 where still
            keep = where >= 0
            if not keep.any():
                continue
            rows = {key: v[keep] for key, v in rows.items()}
            rows["actions"] = np.zeros((int(keep.sum()), *action_shape), action_dtype)
            transition.append(where[keep])
            self.rows.add_episode(rows)
        self.row_transition = np.concatenate(transition)  # rows are never evicted: insertion order
        self.labels: np.ndarray | None = None
        self.pairs = LatentReplay(o.inverse_dynamics_capacity, seed=seed * 1000 + 41)

    def relabel(self, agent: OnlineMSCP, chunk: int = 4096) -> None:
        """Label every transition with q's mode (``agent.label_actions``), reading the frames a chunk at a time."""
        self.set_labels(np.concatenate([agent.label_actions(np.asarray(self.frames[t]), np.asarray(self.frames[t + 1]))
                                        for t in _chunks(self.starts, chunk)]))

    def set_labels(self, labels: np.ndarray) -> None:
        """q's action for each transition (``starts`` order) onto every row of it."""
        self.labels = labels
        self.rows.set_field("actions", labels[self.row_transition])


def build_online_run(cfg: RunConfig, run_dir: Path, pretrained: str | os.PathLike | None) -> OnlineRun:
    """The agent of the run's method, the passive data it uses, the vector env and the replays."""
    o = cfg.online
    spec = method_spec(o.method)
    device = resolve_device(cfg.train.device)
    set_cpu_threads(cfg.train.threads)
    seed = cfg.train.seed
    seed_everything(seed)
    blob = _pretrained_blob(pretrained, device) if pretrained is not None else None
    obs_shape = _observation_shape(cfg, blob)
    action_space = single_action_space(cfg, obs_shape)
    agent = build_agent(cfg, obs_shape, ActionSpec.from_space(action_space), device,
                        blob["agent"] if blob is not None else None, pretrained)
    latent_mode = update_mode(spec, o.update) == "latent"  # frames kept only until their episode's latents are cached

    offline_sampler = offline_actions = None
    if spec.use_offline_data and not latent_mode:  # latent: nothing trains on passive data
        if not cfg.data.path:
            raise UserError(f"online.method={o.method} uses the passive dataset: give --set data.path=DIR")
        dataset = open_dataset(cfg.data.path)
        observations = training_observations(dataset, cfg.data.observations)
        if tuple(observations.shape[1:]) != obs_shape:
            raise UserError(f"{dataset.root}: observations {observations.shape[1:]} differ from the agent's {obs_shape}")
        offline_sampler = passive_goal_sampler(observations, dataset.episodes, cfg, seed=seed * 1000 + 17)
        if spec.policy_data == "offline":  # the oracle: the ONLY reader of ground-truth actions
            offline_actions = np.asarray(dataset.sidecar("actions"))

    env = VectorRollout(cfg, obs_shape, o.num_envs) if spec.collect_online else None
    action_shape = () if hasattr(action_space, "n") else tuple(action_space.shape)
    if latent_mode and (blob is None or not spec.use_pretrained or not spec.collect_online):
        raise UserError(f"online.update=latent trains on a frozen pretrained trunk: online.method={o.method} "
                        "needs online.update=full" + ("" if blob is not None else " (or give --run RUN)"))
    latent = LatentReplay(o.replay_capacity * max(o.latent_goals, 1), seed=seed * 1000 + 31) if latent_mode else None
    replay = ReplayBuffer(
        (o.max_episode_steps + 1 if latent_mode and o.max_episode_steps else o.replay_capacity), obs_shape,
        o.num_envs, obs_dtype=np.uint8 if len(obs_shape) == 3 else np.float32,
        action_shape=action_shape, action_dtype=np.int64 if not action_shape else np.float32,
        **cfg.goal_sampler_kwargs(), seed=seed * 1000 + 29,
    )
    passive = PassiveRows(agent, cfg, obs_shape, seed) if latent_mode and o.passive_actions != "none" else None
    run = OnlineRun(cfg, run_dir, agent, action_space, env, replay, latent, offline_sampler, offline_actions, passive)
    if latent_mode:
        replay.on_commit = run.cache_latents
    return run


def _bar_text(metrics: dict[str, float], st: OnlineLoopState) -> str:
    parts = [f"env/s={metrics.get('env_steps_per_s', 0):.0f}", f"grad/s={metrics.get('grad_steps_per_s', 0):.2f}"]
    if st.last_eval:
        res = st.last_eval["results"]
        parts.append("success " + " ".join(f"{k}={100 * r['success_rate']:.0f}%" for k, r in res.items()))
    elif not math.isnan(metrics.get("train_success_rate", float("nan"))):
        parts.append(f"rollout_success={100 * metrics['train_success_rate']:.0f}%")
    return " ".join(parts) + " " + format_metrics(metrics, BAR_KEYS)
