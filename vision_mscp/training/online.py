"""MSCP's online phase (paper Algorithm 2), CleanRL style: one loop, top to bottom.

    act (random warm-up, then slow SCP subgoal + pi_l at the exploration temperature) -> env step
    -> replay insertion -> update_ratio gradient steps (online + offline batches) -> log
    -> evaluate -> checkpoint

``vision-mscp online --config configs/NAME.yaml --pretrained RUN --out RUN2 [--resume] [--set k=v]``

The run's config is the pretrained run's (network, data, agent), with the online YAML and ``--set``
on top; the network must stay the pretrained one. ``online.method`` picks the method preset
(``vision_mscp.agents.presets``): every method runs this same loop. ``online_only`` needs no
``--pretrained`` (given one, it only borrows its config); ``oracle_hiql`` reads the dataset's true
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

import errno
import json
import math
import os
import shutil
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.agents.online import ActionSpec, OnlineMSCP
from vision_mscp.agents.presets import method_spec, update_mode
from vision_mscp.atomic import atomic_output_file, atomic_write_json
from vision_mscp.config import (
    PretrainConfig,
    config_from_dict,
    config_to_dict,
    deep_merge,
    load_config,
    read_yaml,
    resolve_device,
    save_config,
    seed_everything,
)
from vision_mscp.data import GoalSampler, open_dataset
from vision_mscp.data.latent_replay import LatentReplay
from vision_mscp.data.replay import ReplayBuffer
from vision_mscp.errors import UserError
from vision_mscp.training.checkpoint import (
    CHECKPOINT_DIR,
    check_run_dir,
    finished_run_summary,
    latest_checkpoint,
    load_checkpoint,
    load_final_or_latest,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from vision_mscp.training.evaluate import evaluate_agent, format_results, random_moves
from vision_mscp.training.logger import RunLogger, format_metrics
from vision_mscp.training.pretrain import MODEL_FILE as PRETRAIN_MODEL_FILE
from vision_mscp.training.pretrain import training_observations
from vision_mscp.training.rollout import (
    VectorRollout,
    probe_state_shape,
    single_action_space,
)
from vision_mscp.training.stop import StopRequest, stopped_exit_status

CONFIG_FILE = "config.yaml"
RUN_INFO_FILE = "online_run.json"
MODEL_FILE = "model.pt"
SUMMARY_FILE = "summary.json"
REPLAY_PREFIX = "replay_"
LATENT_PREFIX = "latents_"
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
) -> PretrainConfig:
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
            "the network is fixed by --pretrained: remove the key or match it"
        )
    if cfg.data.observations != base_cfg.data.observations:
        raise UserError(f"{source}: data.observations must stay {base_cfg.data.observations!r} (the pretrained model's)")
    return cfg


# ----------------------------------------------------------------------------- agent and data


def _observation_shape(cfg: PretrainConfig, blob: dict[str, Any] | None) -> tuple[int, ...]:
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
    cfg: PretrainConfig, obs_shape: tuple[int, ...], actions: ActionSpec, device: torch.device,
    pretrained_state: dict[str, torch.Tensor] | None,
) -> OnlineMSCP:
    """The online learner of the run's method, on the pretrained weights (when the method uses them)."""
    spec = method_spec(cfg.online.method)
    base = MSCPAgent(obs_shape, cfg.network, cfg.agent, device=device, amp=cfg.train.amp,
                     cpu_bf16=cfg.train.cpu_bf16, seed=cfg.train.seed)
    if spec.use_pretrained and pretrained_state is not None:
        base.load_state_dict(pretrained_state)
    return OnlineMSCP(base, actions, spec, cfg.online, seed=cfg.train.seed + 1)


def save_online_model(agent: OnlineMSCP, cfg: PretrainConfig, path: Path) -> None:
    """Weights, config, observation shape and action space: what evaluate and viz load."""
    with atomic_output_file(path) as tmp:
        torch.save({"agent": agent.state_dict(), "config": config_to_dict(cfg),
                    "obs_shape": list(agent.base.obs_shape), "action_spec": agent.action_spec.to_dict()}, tmp)


def load_online(run_dir: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[OnlineMSCP, PretrainConfig]:
    """The agent of an online run (``model.pt``, else its latest checkpoint) and the run's config."""
    path, blob = load_final_or_latest(run_dir, MODEL_FILE, "online", map_location=device)
    if "action_spec" not in blob:
        raise UserError(f"{path}: not an online run (no action space recorded); evaluate runs of vision-mscp online")
    cfg = config_from_dict(blob["config"], source=str(path))
    base = MSCPAgent(blob["obs_shape"], cfg.network, cfg.agent, device=device)
    agent = OnlineMSCP(base, ActionSpec.from_dict(blob["action_spec"]), method_spec(cfg.online.method), cfg.online)
    agent.load_state_dict(blob["agent"])
    agent.eval()
    return agent, cfg


def _crossed(step: int, delta: int, every: int) -> bool:
    """True when ``step - delta < k * every <= step`` for some k (a schedule point was passed)."""
    return every > 0 and step // every > (step - delta) // every


# ----------------------------------------------------------------------------- the loop


def online(
    cfg: PretrainConfig,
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
    device = resolve_device(cfg.train.device)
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
        raise UserError(f"online.method={o.method} fine-tunes a pretrained agent: give --pretrained RUN "
                        "(only online_only and oracle_hiql start without one)")

    # ---- agent, data, env, replay
    seed = cfg.train.seed
    seed_everything(seed)
    blob = _pretrained_blob(pretrained, device) if pretrained is not None else None
    obs_shape = _observation_shape(cfg, blob)
    action_space = single_action_space(cfg, obs_shape)
    agent = build_agent(cfg, obs_shape, ActionSpec.from_space(action_space), device,
                        blob["agent"] if blob is not None else None)
    ks = agent.base.target_offsets

    offline_sampler = offline_actions = None
    if spec.use_offline_data and update_mode(spec, o.update) == "full":  # latent: nothing trains on passive data
        if not cfg.data.path:
            raise UserError(f"online.method={o.method} uses the passive dataset: give --set data.path=DIR")
        dataset = open_dataset(cfg.data.path)
        observations = training_observations(dataset, cfg.data.observations)
        if tuple(observations.shape[1:]) != obs_shape:
            raise UserError(f"{dataset.root}: observations {observations.shape[1:]} differ from the agent's {obs_shape}")
        offline_sampler = GoalSampler(observations, dataset.episodes, **cfg.goal_sampler_kwargs(),
                                      seed=seed * 1000 + 17)
        if spec.policy_data == "offline":  # the oracle: the ONLY reader of ground-truth actions
            offline_actions = np.asarray(dataset.sidecar("actions"))

    env = VectorRollout(cfg, obs_shape, o.num_envs) if spec.collect_online else None
    action_shape = () if hasattr(action_space, "n") else tuple(action_space.shape)
    # online.update=latent: frames are kept only until their episode's latents are cached (frozen trunk)
    latent_mode = update_mode(spec, o.update) == "latent"
    if latent_mode and (blob is None or not spec.use_pretrained or not spec.collect_online):
        raise UserError(f"online.update=latent trains on a frozen pretrained trunk: online.method={o.method} "
                        "needs online.update=full" + ("" if blob is not None else " (or give --pretrained RUN)"))
    latent = LatentReplay(o.replay_capacity, seed=seed * 1000 + 31) if latent_mode else None

    def cache_latents(frames: np.ndarray, actions: np.ndarray) -> None:  # a finished episode enters the replay
        rows = agent.episode_latents(frames)
        rows["actions"] = actions[:-1]
        latent.add_episode(rows)

    replay = ReplayBuffer(
        (o.max_episode_steps + 1 if latent_mode and o.max_episode_steps else o.replay_capacity), obs_shape,
        o.num_envs, obs_dtype=np.uint8 if len(obs_shape) == 3 else np.float32,
        action_shape=action_shape, action_dtype=np.int64 if not action_shape else np.float32,
        **cfg.goal_sampler_kwargs(), seed=seed * 1000 + 29, on_commit=cache_latents if latent_mode else None,
    )
    # every input checked (pretrained run, dataset, env): only now is RUN2 written
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir / CONFIG_FILE)
    atomic_write_json(info_path, {"pretrained": str(Path(pretrained).resolve()) if pretrained else None,
                                  "method": o.method})
    act_rng = np.random.default_rng([seed, 101])  # warm-up actions
    named_rngs = {"warmup_actions": act_rng}
    if offline_sampler is not None:
        named_rngs["offline_sampler"] = offline_sampler.rng

    # ---- loop state, fresh or resumed
    st: dict[str, Any] = {"round": 0, "env_steps": 0, "grad_steps": 0, "grad_due": 0.0, "accum": {}, "accum_n": 0,
                          "episodes": 0, "recent_success": [], "recent_length": [], "last_eval": None,
                          "elapsed": 0.0}
    ckpt_path = latest_checkpoint(run_dir) if resume else None
    env_restored = False
    if ckpt_path is not None:
        ckpt = load_checkpoint(ckpt_path, map_location=device)
        agent.load_state_dict(ckpt["agent"])
        agent.load_optimizer_state_dict(ckpt["optimizers"])
        agent.num_updates = ckpt["num_updates"]
        set_rng_state(ckpt["rng"], named_rngs)
        st = ckpt["loop"]
        replay_dir = run_dir / CHECKPOINT_DIR / ckpt["replay_dir"] if ckpt.get("replay_dir") else None
        if replay_dir is not None and replay_dir.is_dir():
            replay = ReplayBuffer.load(replay_dir)
            if latent_mode:
                replay.on_commit = cache_latents
                latent = LatentReplay.load(run_dir / CHECKPOINT_DIR / ckpt["latent_dir"])
        if env is not None and ckpt.get("env_state") is not None:
            env.set_state(ckpt["env_state"], source=ckpt_path)
            env_restored = True
        if env is not None and replay.num_envs != o.num_envs:
            raise UserError(f"{ckpt_path}: saved with {replay.num_envs} workers, the config has {o.num_envs}")
    if env is not None and not env_restored:
        obs0, _ = env.reset(seed=seed * 7919 + 1 + st["round"])
        replay.begin(obs0)  # a resumed MuJoCo run restarts its running episodes here
    elif env is not None and not replay.staging_started:
        replay.begin(env.current[0])  # replay not saved (save_replay=false): refill from the current frames
    recent_success = deque(st["recent_success"], maxlen=100)
    recent_length = deque(st["recent_length"], maxlen=100)
    logger = RunLogger(run_dir, "metrics", tensorboard=True, resume_step=st["env_steps"])
    eval_logger = RunLogger(run_dir, "eval", tensorboard=True, resume_step=st["env_steps"])

    def evaluate_now() -> dict[str, Any]:
        t = time.perf_counter()
        results = evaluate_agent(agent, cfg)
        row = {f"{split}_{k}": (v if v is not None else float("nan")) for split, r in results.items()
               for k, v in r.items() if k in ("success_rate", "mean_success_length")}
        row["grad_steps"] = st["grad_steps"]
        row["eval_seconds"] = time.perf_counter() - t
        st["eval_seconds"] = st.get("eval_seconds", 0.0) + row["eval_seconds"]
        eval_logger.log(st["env_steps"], row)
        st["last_eval"] = {"env_steps": st["env_steps"], "results": results}
        return results

    def checkpoint(elapsed: float) -> None:
        st["recent_success"], st["recent_length"] = list(recent_success), list(recent_length)
        loop = {**st, "elapsed": elapsed}  # st["elapsed"] stays the time before this call's t0
        name = latent_name = None
        if o.save_replay and spec.collect_online:
            name = f"{REPLAY_PREFIX}{st['env_steps']:012d}"
            replay.save(run_dir / CHECKPOINT_DIR / name)
            if latent is not None:
                latent_name = f"{LATENT_PREFIX}{st['env_steps']:012d}"
                latent.save(run_dir / CHECKPOINT_DIR / latent_name)
        save_checkpoint(run_dir, st["env_steps"], {
            "agent": agent.state_dict(), "optimizers": agent.optimizer_state_dict(),
            "num_updates": agent.num_updates, "rng": rng_state(named_rngs), "loop": loop,
            "replay_dir": name, "latent_dir": latent_name, "env_state": env.get_state() if env is not None else None,
            "config": config_to_dict(cfg), "obs_shape": list(obs_shape), "action_spec": agent.action_spec.to_dict(),
        }, keep=1)
        for prefix, keep in ((REPLAY_PREFIX, name), (LATENT_PREFIX, latent_name)):
            for old in (run_dir / CHECKPOINT_DIR).glob(f"{prefix}*"):
                if old.name != keep:
                    shutil.rmtree(old, ignore_errors=True)

    # ---- the loop
    n = o.num_envs
    total_rounds = math.ceil(o.env_steps / n)
    end = total_rounds if stop_after is None else min(total_rounds, st["round"] + stop_after)
    bar = tqdm(total=total_rounds * n, initial=st["env_steps"], desc=f"online {o.method}", unit="step",
               dynamic_ncols=True, disable=None if progress else True)
    t0 = time.perf_counter()
    last_t, last_env, last_grad = t0, st["env_steps"], st["grad_steps"]
    metrics: dict[str, float] = {}
    with StopRequest(f"online {o.method}") as stop:  # SIGINT/SIGTERM: checkpoint, then leave the loop
        try:
            while st["round"] < end:
                # 1. act (Alg. 2 line 5): random warm-up, then slow SCP + pi_l at the exploration temperature
                if env is not None:
                    obs, goal = env.current
                    if st["round"] < o.warmup_steps:
                        actions = random_moves(cfg, action_space, act_rng, n)
                    else:
                        actions = agent.act(obs, goal, temperature=cfg.agent.exploration_temperature)
                    res = env.step(actions)
                    replay.add(actions, res.obs, res.done, res.final_obs)  # line 6
                    for i in np.flatnonzero(res.done).tolist():
                        recent_success.append(float(res.success[i]))
                        recent_length.append(int(res.lengths[i]))
                        st["episodes"] += 1
                st["round"] += 1
                st["env_steps"] += n
                bar.update(n)

                # 2. update at the update ratio (lines 7-16), once past the warm-up and with replay data
                has_data = latent.num_transitions > 0 if latent is not None else replay.can_sample
                ready = (env is None) or (st["round"] > o.warmup_steps and has_data)
                if ready:
                    st["grad_due"] += o.update_ratio
                    while st["grad_due"] >= 1.0 and latent is not None:  # frozen trunk: MLP-only steps
                        out = agent.latent_update(latent.sample(o.batch_size))
                        st["grad_due"] -= 1.0
                        st["grad_steps"] += 1
                        for k, v in out.items():
                            st["accum"][k] = st["accum"].get(k, 0.0) + v
                        st["accum_n"] += 1
                    while st["grad_due"] >= 1.0:
                        on_batch = on_actions = off_batch = off_actions = None
                        if env is not None:
                            on_batch, on_actions = replay.sample(o.batch_size, ks)  # line 8
                        if offline_sampler is not None:
                            off_batch = offline_sampler.sample(o.batch_size, ks)  # line 7
                            if offline_actions is not None:
                                off_actions = offline_actions[off_batch.idx]
                        out = agent.online_update(on_batch, off_batch, on_actions, off_actions)
                        st["grad_due"] -= 1.0
                        st["grad_steps"] += 1
                        for k, v in out.items():
                            st["accum"][k] = st["accum"].get(k, 0.0) + v
                        st["accum_n"] += 1

                # 3. log
                if _crossed(st["env_steps"], n, o.log_every) or st["round"] == total_rounds:
                    now = time.perf_counter()
                    metrics = {k: v / st["accum_n"] for k, v in st["accum"].items()} if st["accum_n"] else {}
                    dt = max(now - last_t, 1e-9)
                    metrics.update({
                        "env_steps_per_s": (st["env_steps"] - last_env) / dt,
                        "grad_steps_per_s": (st["grad_steps"] - last_grad) / dt,
                        "grad_steps": st["grad_steps"], "episodes": st["episodes"],
                        "replay_frames": replay.num_frames,
                        "train_success_rate": float(np.mean(recent_success)) if recent_success else float("nan"),
                        "train_episode_length": float(np.mean(recent_length)) if recent_length else float("nan"),
                    })
                    last_t, last_env, last_grad = now, st["env_steps"], st["grad_steps"]
                    st["accum"], st["accum_n"] = {}, 0
                    logger.log(st["env_steps"], metrics)
                    bar.set_postfix_str(_bar_text(metrics, st))

                # 4. evaluate (learning curve) and 5. checkpoint
                if _crossed(st["env_steps"], n, o.eval_every) and st["round"] < total_rounds:
                    evaluate_now()
                    bar.set_postfix_str(_bar_text(metrics, st))
                stopping = stop.signal is not None and st["round"] < total_rounds
                if (_crossed(st["env_steps"], n, o.checkpoint_every) or stopping) and st["round"] < total_rounds:
                    checkpoint(st["elapsed"] + time.perf_counter() - t0)  # a stop loses nothing
                if stopping:
                    break
                # online.max_seconds: the time budget (learning-curve evaluations excluded) ends the run
                spent = st["elapsed"] + time.perf_counter() - t0 - st.get("eval_seconds", 0.0)
                if o.max_seconds and spent >= o.max_seconds and st["round"] < total_rounds:
                    st["out_of_time"] = True
                    break
        finally:
            bar.close()

    elapsed = st["elapsed"] + time.perf_counter() - t0
    finished = st["round"] >= total_rounds or bool(st.get("out_of_time"))
    summary: dict[str, Any] = {"method": o.method, "env_id": o.env_id, "env_steps": st["env_steps"],
                               "grad_steps": st["grad_steps"], "finished": finished, "seconds": round(elapsed, 2),
                               "pretrained": str(Path(pretrained).resolve()) if pretrained else None}
    if finished:
        results = evaluate_now()
        summary["final_eval"] = results  # greedy, the protocol's; and the policy as it explores:
        summary["final_eval_sampled"] = evaluate_agent(agent, cfg, temperature=cfg.agent.exploration_temperature)
        if st.get("out_of_time"):
            summary["ended_by"] = f"online.max_seconds={o.max_seconds:g}"  # a budget, not a signal: exit 0
        checkpoint(elapsed)
        save_online_model(agent, cfg, run_dir / MODEL_FILE)
    if stop.signal is not None and not finished:
        summary["stopped_by"] = stop.name
    summary["last_metrics"] = metrics
    summary["env_steps_per_s"] = round(st["env_steps"] / max(elapsed, 1e-9), 2) if env is not None else 0.0
    summary["grad_steps_per_s"] = round(st["grad_steps"] / max(elapsed, 1e-9), 3)
    logger.close()
    eval_logger.close()
    if env is not None:
        env.close()
    if finished:
        atomic_write_json(run_dir / SUMMARY_FILE, summary)
    return summary


def _bar_text(metrics: dict[str, float], st: dict[str, Any]) -> str:
    parts = [f"env/s={metrics.get('env_steps_per_s', 0):.0f}", f"grad/s={metrics.get('grad_steps_per_s', 0):.2f}"]
    if st.get("last_eval"):
        res = st["last_eval"]["results"]
        parts.append("success " + " ".join(f"{k}={100 * r['success_rate']:.0f}%" for k, r in res.items()))
    elif not math.isnan(metrics.get("train_success_rate", float("nan"))):
        parts.append(f"rollout_success={100 * metrics['train_success_rate']:.0f}%")
    return " ".join(parts) + " " + format_metrics(metrics, BAR_KEYS)


# ----------------------------------------------------------------------------- CLI


def cmd_online(args) -> int:
    overrides = list(args.set or [])
    saved = Path(args.out) / CONFIG_FILE
    if args.resume and args.config is None and saved.exists():
        cfg = load_config(saved, overrides)
    else:
        cfg = build_online_config(args.config, args.pretrained, overrides)
    try:
        summary = online(cfg, args.out, pretrained=args.pretrained, resume=args.resume, progress=not args.quiet)
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
        raise UserError(f"{exc.filename or args.out}: no space left on the device; free some space and continue with "
                        f"vision-mscp online --out {args.out} --resume (the last checkpoint is intact)") from None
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
    return stopped_exit_status(summary, f"{summary['env_steps']} env steps", f"vision-mscp online --out {args.out} --resume")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "online",
        help="online RL from a pretrained MSCP agent (Algorithm 2), or any baseline preset",
        description=(
            "Online phase of MSCP: roll out the slow SCP's subgoals and the low-level policy in num_envs "
            "workers, store frames in a replay buffer relabelled like the passive data, fine-tune V (half "
            "online, half offline), learn V_f (Eq. 11) and the policy (Eq. 12, online data only), "
            "optionally the SCPs. Methods (online.method): mscp, hiql, mscp_no_Al, mscp_no_slow, "
            "mscp_no_scp_tuning, oracle_hiql, online_only. Evaluates periodically (eval.csv) and at the end."
        ),
    )
    p.add_argument("--config", help="online YAML (see configs/online_*.yaml); applied on top of the pretrained config")
    p.add_argument("--pretrained", metavar="RUN", help="pretraining run directory (not needed for online_only)")
    p.add_argument("--out", required=True, metavar="RUN2", help="online run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN2 from its last checkpoint")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config key, e.g. online.method=hiql or online.env_steps=100000")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_online)
