"""vision_mscp.nets: IMPALA and MLP encoders, goal representation, value ensemble, SCP and policy heads."""

from vision_mscp.nets.encoders import (
    IMPALA_VARIANTS,
    ImpalaCNN,
    MLPEncoder,
    ProjectedEncoder,
    ResidualBlock,
    frames_to_input,
    init_weights,
    make_encoder,
)
from vision_mscp.nets.heads import (
    MLP,
    CategoricalPolicy,
    GaussianSCP,
    GoalConditionedValue,
    GoalRepresentation,
    MixtureSCP,
    TanhGaussianPolicy,
    ValueEnsemble,
    diag_gaussian_log_prob,
    length_normalize,
    mixture_component,
    mixture_log_prob,
)

__all__ = [
    "IMPALA_VARIANTS",
    "MLP",
    "CategoricalPolicy",
    "GaussianSCP",
    "GoalConditionedValue",
    "GoalRepresentation",
    "ImpalaCNN",
    "MixtureSCP",
    "MLPEncoder",
    "ProjectedEncoder",
    "ResidualBlock",
    "TanhGaussianPolicy",
    "ValueEnsemble",
    "diag_gaussian_log_prob",
    "frames_to_input",
    "init_weights",
    "mixture_component",
    "mixture_log_prob",
    "length_normalize",
    "make_encoder",
]
