"""Parameterized motion skills (paper and reference semantics) and skill parameter recovery."""

from asap_jax.skills import reference
from asap_jax.skills.paper import (
    SkillSpace,
    generate,
    path_coefficients,
    speed_profile,
    to_ego,
    to_physical,
    to_unit,
    to_world,
)
from asap_jax.skills.recovery import (
    RecoveryConfig,
    RecoveryResult,
    make_recovery,
    make_reference_recovery,
    recover,
    recover_one,
    recover_reference,
    reference_cost,
    segment_demonstration,
)

__all__ = [
    "RecoveryConfig",
    "RecoveryResult",
    "SkillSpace",
    "generate",
    "make_recovery",
    "make_reference_recovery",
    "path_coefficients",
    "recover",
    "recover_one",
    "recover_reference",
    "reference",
    "reference_cost",
    "segment_demonstration",
    "speed_profile",
    "to_ego",
    "to_physical",
    "to_unit",
    "to_world",
]
