"""Fakes for tests: a tiny pure-JAX continuous-control task, a 2-D point mass reaching the origin.

The agent observes its position p ∈ [−1, 1]² (or a rendered 16×16 uint8 image of it), commands a
velocity a ∈ [−1, 1]² (p ← p + 0.1 a), and earns −‖p‖ per step. Reaching ‖p‖ < 0.1 terminates
with success; 20 steps truncate. A uniform random policy scores about −15 per episode, the
optimal one about −3.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from asap_jax.training.runner import FAST_COMPILE

STEP_SIZE = 0.1
GOAL_RADIUS = 0.1
MAX_STEPS = 20
IMAGE_SIZE = 16

# Tests are dominated by XLA compile time on CPU; the lowest backend optimisation level compiles
# ~2× faster and the tiny programs still run fast.
fast_jit = functools.partial(jax.jit, compiler_options=FAST_COMPILE)


@struct.dataclass
class PointMassState:
    pos: jax.Array  # (2,)
    time: jax.Array  # () int32


@struct.dataclass
class PointMassParams:
    step_size: float = STEP_SIZE


def render(pos: jax.Array) -> jax.Array:
    """(2,) position → (16, 16, 2) uint8 image: a Gaussian blob and a constant channel."""
    grid = jnp.linspace(-1.2, 1.2, IMAGE_SIZE)
    xx, yy = jnp.meshgrid(grid, grid, indexing="xy")
    blob = jnp.exp(-((xx - pos[0]) ** 2 + (yy - pos[1]) ** 2) / (2 * 0.15**2))
    image = jnp.stack([blob, jnp.full_like(blob, 0.5)], axis=-1)
    return (255 * image).astype(jnp.uint8)


class PointMass:
    """Auto-resetting point-mass env following `asap_jax.types.Environment`.

    Args:
        image: observe a rendered (16, 16, 2) uint8 image instead of the (2,) position.

    Attributes:
        traces: how many times ``reset`` and ``step`` have been traced (Python side effects run
            only while tracing), to check that compiled programs are reused, as brax's
            ``envs/fast.py`` does.
    """

    action_size = 2

    def __init__(self, image: bool = False):
        self.image = image
        self.observation_shape = (IMAGE_SIZE, IMAGE_SIZE, 2) if image else (2,)
        self.observation_dtype = jnp.uint8 if image else jnp.float32
        self.default_params = PointMassParams()
        self.traces = {"reset": 0, "step": 0}

    def _observe(self, pos: jax.Array) -> jax.Array:
        return render(pos) if self.image else pos

    def reset(self, key, params):
        self.traces["reset"] += 1
        pos = jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)
        state = PointMassState(pos=pos, time=jnp.zeros((), jnp.int32))
        return self._observe(pos), state

    def step(self, key, state, action, params):
        self.traces["step"] += 1
        pos = jnp.clip(state.pos + params.step_size * jnp.clip(action, -1.0, 1.0), -1.5, 1.5)
        dist = jnp.linalg.norm(pos)
        time = state.time + 1
        terminated = dist < GOAL_RADIUS
        truncated = (time >= MAX_STEPS) & ~terminated
        done = terminated | truncated
        final_obs = self._observe(pos)
        reset_obs, reset_state = self.reset(key, params)
        next_state = jax.tree.map(
            lambda r, s: jnp.where(done, r, s), reset_state, PointMassState(pos=pos, time=time)
        )
        obs = jnp.where(done, reset_obs, final_obs)
        info = {
            "final_observation": final_obs,
            "scene": pos,
            "metrics": {"success": terminated.astype(jnp.float32), "final_distance": dist},
        }
        return obs, next_state, -dist, terminated, truncated, info
