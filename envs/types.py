"""The scene-environment contract that the wrappers, the skill env and the Gym adapter rely on.

``envs.HighwayEnv`` implements it; every ``envs.Wrapper`` forwards it, so a wrapped highway env
(``AutoResetWrapper``, ``asap_jax.skill_env.SkillEnv``) implements it too. The contract extends
the trainers' ``asap_jax.types.Environment`` (``reset``/``step`` and the spaces) with the pieces
a step is built from, as waymax's ``AbstractEnvironment`` does:

    reset_state    a new episode's state, no observation (auto-reset draws one every step);
    observe        the observation of a state;
    transition     one simulation step without the observation (skills chain T of them);
    end_flags      ``(terminated, truncated)`` of a state;
    metrics        the episode metrics of a state;
    timed_out      whether the time limit ended the episode;
    scene          the highway ``EnvState`` inside a (possibly wrapped) state, for drawing.

All functions are pure and act on one environment (batch with ``jax.vmap``). ``State`` is the
state pytree a wrapper's ``reset``/``step`` returns: ``EnvState`` for the highway env and for
wrappers that keep its state as is; a wrapper that wraps the state must override ``scene``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import jax

from envs.highway.config import EnvParams, HighwayConfig
from envs.highway.state import Ego, EnvState

State = Any
# One observation: a (D,) float32 vector, an (H, W, C) uint8 raster, or in "both" mode a dict
# {"vector": (D,), "bev": (H, W, C)}.
Observation = Any
ObservationShape = tuple[int, ...] | dict[str, tuple[int, ...]]
Info = dict[str, Any]
StepResult = tuple[Observation, State, jax.Array, jax.Array, jax.Array, Info]


@runtime_checkable
class SceneEnv(Protocol):
    """A functional driving environment over a highway scene (one environment, no batch axis).

    ``isinstance(env, SceneEnv)`` checks that every member below exists (not the signatures).

    Attributes:
        config: the static ``HighwayConfig`` (shapes, ``dt`` in s, body sizes in m).
        action_size: number of action dimensions; actions are float32 in [-1, 1]^action_size
            (2 for ``[steer, accel]``; a skill env has its own).
        observation_shape: shape of one observation, e.g. ``(D,)`` or ``(H, W, 5)``; a dict
            ``{"vector": (D,), "bev": (H, W, 5)}`` in ``"both"`` mode.
        observation_dtype: ``float32`` (vector), ``uint8`` (BEV) or a dict of both.
    """

    config: HighwayConfig
    action_size: int
    observation_shape: ObservationShape
    observation_dtype: Any

    def default_params(self) -> EnvParams:
        """The default traced parameters (speeds in m/s, gains, reward weights)."""
        ...

    def reset_state(self, key: jax.Array, params: EnvParams) -> State:
        """A new episode's state, without computing the observation.

        Args:
            key: one PRNG key (``jax.random.key`` () or ``jax.random.PRNGKey`` (2,) uint32).
            params: traced parameters.

        Returns:
            The episode's initial state.
        """
        ...

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[Observation, State]:
        """Start an episode.

        Args:
            key: one PRNG key.
            params: traced parameters.

        Returns:
            ``(obs, state)``: obs of ``observation_shape`` and ``observation_dtype``.
        """
        ...

    def step(
        self, key: jax.Array, state: State, action: jax.Array, params: EnvParams
    ) -> StepResult:
        """Advance one decision step.

        Args:
            key: one PRNG key.
            state: current state.
            action: (action_size,) float in [-1, 1].
            params: traced parameters.

        Returns:
            ``(obs, state, reward, terminated, truncated, info)``: reward a () float32,
            terminated and truncated () bool, info a dict with ``"reward_terms"`` (name → ()
            float32), ``"metrics"`` (name → () float32) and the () bool event flags
            ``"crashed"``, ``"out_of_road"``, ``"arrived"`` and ``"timeout"``.
        """
        ...

    def observe(self, state: State, params: EnvParams) -> Observation:
        """The observation of ``state``, of ``observation_shape`` and ``observation_dtype``."""
        ...

    def transition(
        self,
        key: jax.Array,
        state: State,
        move_ego: Callable[[Ego], Ego],
        params: EnvParams,
    ) -> tuple[State, jax.Array, jax.Array, jax.Array, Info]:
        """One simulation step of ``config.dt`` s without the observation.

        A step on a finished episode changes nothing and returns zero reward.

        Args:
            key: one PRNG key.
            state: current state.
            move_ego: maps the ego state to the next one (kinematic bicycle, trajectory point).
            params: traced parameters.

        Returns:
            ``(state, reward, terminated, truncated, info)``, as ``step`` without the
            observation.
        """
        ...

    def end_flags(self, state: State) -> tuple[jax.Array, jax.Array]:
        """``(terminated, truncated)`` of ``state``, each () bool."""
        ...

    def metrics(self, state: State) -> dict[str, jax.Array]:
        """Episode metrics so far (final on the episode's last step), name → () float32."""
        ...

    def timed_out(self, state: State) -> jax.Array:
        """() bool, the time limit ended the episode (without a crash or arrival)."""
        ...

    def scene(self, state: State) -> EnvState:
        """The highway ``EnvState`` inside ``state`` (the state itself for the highway env)."""
        ...
