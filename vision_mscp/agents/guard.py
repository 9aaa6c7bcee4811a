"""What MSCPAgent and OnlineMSCP share around a gradient step: one device sync for the figures,
the NaN/Inf guard (skip the step and warn, stop after several in a row), optimiser checkpointing."""

from __future__ import annotations

import math
import warnings

import torch

from vision_mscp.errors import UserError

SCP_GROUPS = ("slow_scp", "fast_scp")
"""The optimiser groups of the slow and fast SCP: the groups ``agent.scp_lr`` and ``agent.scp_max_grad_norm`` apply to."""


#: the devices whose fused Adam kernel torch has on every version this package supports
FUSED_ADAM_DEVICES = ("cpu", "cuda")


def make_adam(params: list[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam over ``params`` (torch's defaults), with its fused kernel where the parameters' device has one: the
    same update in one pass over the parameters instead of several tensor operations each (about 2.4x faster on
    the CPU at pretraining's 1.1M parameters, benchmarks/bench_adam.py)."""
    devices = {p.device.type for p in params}
    fused = len(devices) == 1 and devices <= set(FUSED_ADAM_DEVICES) and all(p.is_floating_point() for p in params)
    return torch.optim.Adam(params, lr=lr, fused=fused or None)


class NonFiniteLossError(UserError):
    """Too many gradient steps in a row had a NaN or Inf loss or gradient."""


class GuardedOptimizers:
    """Mixin; the class sets ``optimizers`` (name -> optimiser), ``nonfinite_streak``,
    ``num_updates`` and ``cfg`` (an AgentConfig with ``max_consecutive_nonfinite``)."""

    optimizers: dict[str, torch.optim.Optimizer]
    nonfinite_streak: int
    num_updates: int

    @staticmethod
    def _figures(named: dict[str, torch.Tensor]) -> dict[str, float]:
        """Every 0-d tensor as a float, with one device sync for all of them."""
        values = torch.stack([t.detach().float().reshape(()) for t in named.values()]).cpu().tolist()
        return dict(zip(named, values, strict=True))

    def _skip_nonfinite(self, out: dict[str, float], checked: list[str], phase: str, hint: str) -> bool:
        """True (and the step must be dropped) when a checked figure is NaN/Inf.

        Zeroes the gradients, counts the streak, warns, and raises NonFiniteLossError once the
        streak reaches ``agent.max_consecutive_nonfinite``. Sets ``out["skipped"]``.
        """
        bad = [k for k in checked if not math.isfinite(out[k])]
        if not bad:
            out["skipped"] = 0.0
            return False
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        self.nonfinite_streak += 1
        out["skipped"] = 1.0
        limit = self.cfg.max_consecutive_nonfinite
        detail = ", ".join(f"{k}={out[k]}" for k in bad)
        if self.nonfinite_streak >= limit:
            raise NonFiniteLossError(
                f"{phase}: {self.nonfinite_streak} gradient steps in a row had a non-finite loss or gradient "
                f"(last: {detail}); {hint}"
            )
        warnings.warn(
            f"{phase} update {self.num_updates + 1}: non-finite {detail}; step skipped "
            f"({self.nonfinite_streak} of at most {limit - 1} in a row)",
            RuntimeWarning,
            stacklevel=3,
        )
        return True

    def _clip_gradients(self, groups: dict[str, list[torch.nn.Parameter]], norms: dict[str, float]) -> None:
        """Scale each group's gradients down to an L2 norm of ``agent.max_grad_norm`` (0: off), or of
        ``agent.scp_max_grad_norm`` for the SCPs' groups when that is not negative.

        ``norms`` are the groups' norms already measured for the logs ("grad_norm_<group>", before
        clipping), so clipping costs one multiply per gradient of a group above the limit.
        """
        for name, params in groups.items():
            limit = self.cfg.max_grad_norm
            if name in SCP_GROUPS and self.cfg.scp_max_grad_norm >= 0:
                limit = self.cfg.scp_max_grad_norm
            norm = norms[f"grad_norm_{name}"]
            if limit > 0 and norm > limit:
                torch.nn.utils.clip_grads_with_norm_(params, limit, torch.tensor(norm))

    def optimizer_state_dict(self) -> dict[str, dict]:
        """{name: optimizer.state_dict()} for every optimizer."""
        return {name: opt.state_dict() for name, opt in self.optimizers.items()}

    def load_optimizer_state_dict(self, state: dict[str, dict]) -> None:
        """Restore what :meth:`optimizer_state_dict` returned (names must match)."""
        if set(state) != set(self.optimizers):
            raise UserError(
                f"checkpoint: optimizer names {sorted(state)} do not match the agent's {sorted(self.optimizers)}"
            )
        for name, opt in self.optimizers.items():
            kernel = {k: opt.param_groups[0].get(k) for k in ("fused", "foreach")}
            opt.load_state_dict(state[name])
            for group in opt.param_groups:  # a checkpoint from another device keeps this one's Adam kernel
                group.update(kernel)
