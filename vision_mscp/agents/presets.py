"""The methods of the paper's tables as presets of ONE online learner (never forks of it).

Every method runs the same code: :class:`vision_mscp.agents.online.OnlineMSCP` and the loop in
``vision_mscp.training.online``. A preset only flips the switches of :class:`MethodSpec`; the
hyperparameters (C_f, h, tau, beta, ...) stay in the config. Pick one with
``--set online.method=NAME``.

    spec = method_spec("hiql")       # MethodSpec(fast_guidance=False, ...)
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Literal

from vision_mscp.errors import UserError


@dataclass(frozen=True)
class MethodSpec:
    """The switches that tell the methods apart. The defaults are full MSCP."""

    fast_guidance: bool = True
    """Eq. 12's C_f * A_f term (fast-SCP guidance); False is C_f = 0, i.e. HIQL."""
    slow_guidance: bool = True
    """Eq. 12's A_l term (slow-SCP / value guidance); False is the "w/o A_l" ablation."""
    policy_goal: Literal["subgoal", "goal"] = "subgoal"
    """What pi_l and V_f are conditioned on: the slow SCP's latent subgoal w, or the final goal phi([g ; s])."""
    tune_scps: bool | None = None
    """Force SCP fine-tuning on (True) or off (False); None follows ``online.tune_scps``."""
    tune_value: bool | None = None
    """Force value fine-tuning on or off; None follows ``online.tune_value``."""
    use_pretrained: bool = True
    """Start from the pretrained V and SCPs (False: fresh networks, even when a pretrained run is given)."""
    use_offline_data: bool = True
    """Use the passive dataset's batches (value and SCP fine-tuning; the oracle's policy)."""
    collect_online: bool = True
    """Act in the environment and learn from replay (False: purely offline training, evaluation only)."""
    policy_data: Literal["online", "offline"] = "online"
    """Where pi_l learns from: replay (online actions) or the dataset with its TRUE actions (oracle only)."""
    update: Literal["full", "latent"] | None = None
    """Force ``online.update`` (None follows the config): a method with no pretrained trunk to freeze, or no online
    transitions to cache, always runs Algorithm 2's full update."""


#: name -> overrides of MethodSpec's defaults. Each line is one method of the paper's tables.
PRESETS: dict[str, dict] = {
    # Full MSCP (Algorithm 2): slow-SCP subgoals, A_l + C_f * A_f, value and SCPs fine-tuned.
    "mscp": {},
    # Passive HIQL (Table 2): the same learner with C_f = 0, i.e. the slow SCP's guidance only.
    "hiql": {"fast_guidance": False},
    # Table 3 "w/o A_l": fast-SCP guidance only, still conditioned on the slow SCP's subgoal.
    "mscp_no_Al": {"slow_guidance": False},
    # Table 3 "w/o slow SCP" (AF-Guide-like): policy on the final goal, fast guidance only.
    "mscp_no_slow": {"policy_goal": "goal", "slow_guidance": False},
    # Not in the paper: a flat policy on the final goal guided by the value alone, A = V(s', g) - V(s, g)
    # (OGBench's GCIVL): no SCP acts or guides, so it shows what the pretrained value gives a policy by itself.
    "gcivl": {"policy_goal": "goal", "fast_guidance": False},
    # Table 8: the pretrained SCPs stay frozen online.
    "mscp_no_scp_tuning": {"tune_scps": False},
    # Offline HIQL with the dataset's TRUE actions (Table 2's oracle): no env interaction, the policy
    # learns from offline batches with A_l from V. The only method that may read actions.
    "oracle_hiql": {"fast_guidance": False, "collect_online": False, "policy_data": "offline", "update": "full"},
    # No pretraining and no passive data: the same learner from scratch, V and SCPs learnt from replay.
    "online_only": {"use_pretrained": False, "use_offline_data": False, "tune_scps": True, "tune_value": True,
                    "update": "full"},
}

_FIELDS = {f.name for f in fields(MethodSpec)}
for _name, _overrides in PRESETS.items():  # a typo in the table is a bug, caught at import
    assert set(_overrides) <= _FIELDS, (_name, set(_overrides) - _FIELDS)


def update_mode(spec: MethodSpec, configured: str) -> str:
    """The online update a method runs: its preset's forced mode, else ``online.update``."""
    return spec.update or configured


def method_spec(name: str) -> MethodSpec:
    """The :class:`MethodSpec` of a preset name (UserError for an unknown one)."""
    if name not in PRESETS:
        raise UserError(f"online.method {name!r}: unknown method; choose one of {', '.join(PRESETS)}")
    spec = replace(MethodSpec(), **PRESETS[name])
    if spec.policy_data == "offline" and spec.collect_online:
        raise AssertionError(f"preset {name}: an offline-action policy must not also collect")  # table bug
    return spec
