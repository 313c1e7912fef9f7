"""Parameterized motion skills (paper and reference semantics) and skill parameter recovery.

Modules: :mod:`~asap_jax.skills.paper` (the paper's generator), :mod:`~asap_jax.skills.recovery`
(its inverse), :mod:`~asap_jax.skills.reference` (the released code's generator and its inverse),
:mod:`~asap_jax.skills.solver` (the batched multistart least-squares both inverses share) and
:mod:`~asap_jax.skills.numerics` (small shared array kernels).
"""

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
    RecoveryResult,
    make_recovery,
    recover,
    recover_one,
    segment_demonstration,
)
from asap_jax.skills.reference import (
    make_reference_recovery,
    recover_reference,
    reference_cost,
)
from asap_jax.skills.solver import RecoveryConfig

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
