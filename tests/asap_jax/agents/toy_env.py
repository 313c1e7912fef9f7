"""The point mass of `asap_jax.testing.fakes`, under the name older test modules import."""

from asap_jax.testing.fakes import (  # noqa: F401
    FAST_COMPILE,
    GOAL_RADIUS,
    IMAGE_SIZE,
    MAX_STEPS,
    STEP_SIZE,
    PointMass,
    PointMassParams,
    PointMassState,
    fast_jit,
    render,
)
