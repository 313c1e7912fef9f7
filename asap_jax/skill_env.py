"""The skill-space environment: one action = one motion skill = T simulation steps (a semi-MDP).

``SkillEnv`` is an ``envs.Wrapper`` around a scene environment (``envs.types.SceneEnv``: the
functional API plus the ``transition(key, state, move_ego, params)`` building block, as
``envs.HighwayEnv``); it keeps the scene's state, spaces and contract and replaces the action
space and ``step``. Each ``step``
turns an action in [-1, 1]^k into a skill, executes it over T simulation steps inside one
``lax.scan`` and computes the observation once, at the end:

    ``"paper"``      θ = (y_e, φ_e, v_e, a_e), ``asap_jax.skills.generate`` from the current speed
                     and acceleration; the ego follows the skill's T positions (the original's
                     teleport execution: heading from the displacement, speed = displacement/dt).
    ``"reference"``  the released code's 3-parameter generator (``asap_jax.skills.reference``)
                     with a0 = 0, executed the same way.
    ``"constant"``   Constant-SAC's action space: one ``[steer, accel]`` control held for T steps
                     through the kinematic bicycle.

The reward is the sum of the T per-step rewards. When the episode ends inside a skill the
inner environment freezes (a step on a finished episode adds nothing), so later steps of the
skill add no reward. ``info["trajectory"]`` holds the planned world positions (T, 2) and
``info["executed"]`` the ego states actually reached (T, 5) [x, y, heading, speed, accel], for
drawing and for recording demonstrations.
"""

from __future__ import annotations

from typing import Any, Literal

import jax
import jax.numpy as jnp

from asap_jax import SKILL_GYM_ID, skills
from asap_jax.skills import reference as reference_skills
from envs import ego as ego_lib
from envs import validation
from envs.wrappers import Wrapper

SkillKind = Literal["paper", "reference", "constant"]
SKILL_KINDS = ("paper", "reference", "constant")
# Longest horizon of the reference generator: its 30-m path at 1 m per step at most.
REFERENCE_MAX_HORIZON = 29
# What the action components stand for, per skill kind (for error messages).
_LAYOUTS = {
    "paper": "[y_e, φ_e, v_e, a_e]",
    "reference": "[lateral offset, yaw, end speed]",
    "constant": "[steer, accel]",
}


class SkillEnv(Wrapper):
    """Motion-skill actions over a control-space environment.

    Everything but the action space, ``reset`` and ``step`` is forwarded to ``env``
    (``envs.Wrapper``): ``config``, the observation spaces, ``default_params``,
    ``reset_state``, ``observe``, ``transition`` (one simulation step), ``end_flags``,
    ``metrics``, ``timed_out`` and ``scene``. Like every wrapper it hashes and compares by
    identity.

    Args:
        env: the control-space scene environment (``envs.HighwayEnv`` or a wrapper of one).
        skill: ``"paper"``, ``"reference"`` or ``"constant"``.
        horizon: T, simulation steps per skill (the paper's ablation uses 1, 5, 10 and 20).
        space: the paper skill space; defaults to ``SkillSpace(horizon=horizon, dt=env dt)``.
    """

    def __init__(
        self,
        env: Any,
        skill: SkillKind = "paper",
        horizon: int = 10,
        space: skills.SkillSpace | None = None,
    ):
        if skill not in SKILL_KINDS:
            raise ValueError(f"skill must be one of {SKILL_KINDS}, got {skill!r}.")
        validation.check_int(
            "SkillEnv", "horizon", horizon, lo=1, what="an integer number of simulation steps"
        )
        if skill == "reference" and horizon > REFERENCE_MAX_HORIZON:
            raise ValueError(
                "the reference generator's 30-m path supports horizons up to "
                f"{REFERENCE_MAX_HORIZON} steps (1 m per step at most); got {horizon}."
            )
        super().__init__(env)
        self.skill = skill
        self.horizon = horizon
        if space is None:
            space = skills.SkillSpace(horizon=horizon, dt=env.config.dt)
        validation.check_type("SkillEnv", "space", space, skills.SkillSpace)
        if space.horizon != horizon or space.dt != env.config.dt:
            raise ValueError(
                f"space.horizon ({space.horizon}) and space.dt ({space.dt}) must equal the "
                f"skill horizon ({horizon}) and the environment's dt ({env.config.dt})."
            )
        self.space = space

    # ------------------------------------------------------------------ contract

    @property
    def action_size(self) -> int:
        """4 for paper skills, 3 for reference skills, 2 for constant controls."""
        return {"paper": 4, "reference": 3, "constant": 2}[self.skill]

    @property
    def action_layout(self) -> str:
        """What the action components stand for (quoted by shape errors)."""
        return _LAYOUTS[self.skill]

    def reset(self, key: jax.Array, params: Any) -> tuple[Any, Any]:
        """Start an episode from one PRNG key. Returns ``(obs, state)``, the scene's own state."""
        validation.check_key("SkillEnv.reset", key)
        return self.env.reset(key, params)

    # ------------------------------------------------------------------ skills

    def plan(self, state: Any, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The skill an action stands for, from the current ego state.

        Args:
            state: the scene state (its ``ego`` is the skill's start state).
            action: (k,) action in [-1, 1]^k (sanitised: clipped, non-finite values → 0/±1).

        Returns:
            ``(positions, theta)``: (T, 2) world positions the ego will follow (for
            ``"constant"``, an open-loop bicycle prediction) and the physical skill parameters
            (paper: (4,) [m, rad, m/s, m/s²]; reference: (3,) [m, deg, m/s]; constant: the
            (2,) control).
        """
        action = ego_lib.sanitize_action(action)
        ego = state.ego
        origin = jnp.stack([ego.x, ego.y])
        if self.skill == "paper":
            theta = skills.to_physical(self.space, action)
            local = skills.generate(self.space, theta, ego.speed, ego.accel)
            return skills.to_world(local, origin, ego.heading)[:, :2], theta
        if self.skill == "reference":
            theta = reference_skills.action_to_params(action)
            local = reference_skills.generate(theta[0], theta[1], ego.speed, theta[2], self.horizon)
            c, s = jnp.cos(ego.heading), jnp.sin(ego.heading)
            xy = local[1:, :2]
            world = origin + jnp.stack(
                [c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], -1
            )
            return world, theta

        def predict(e, _):
            e = ego_lib.bicycle_step(self.config, e, action)
            return e, jnp.stack([e.x, e.y])

        _, world = jax.lax.scan(predict, ego, None, length=self.horizon)
        return world, action

    def step(
        self, key: jax.Array, state: Any, action: jax.Array, params: Any
    ) -> tuple[Any, Any, jax.Array, jax.Array, jax.Array, dict]:
        """Execute one skill (T simulation steps) and observe once.

        Returns:
            ``(obs, state, reward, terminated, truncated, info)``: the reward is the sum over the
            skill's steps; ``info`` holds the summed ``"reward_terms"``, the final ``"metrics"``
            and event flags, ``"trajectory"`` (T, 2) planned positions, ``"executed"`` (T, 5)
            ego states [x, y, heading, speed, accel], ``"theta"`` and ``"sim_steps"`` (steps
            executed before the episode ended, ≤ T).

        Raises:
            ValueError: (at trace time) a key or action of the wrong shape or dtype; actions
                are (action_size,) floats, one per environment (batch with ``jax.vmap``).
        """
        owner = f"SkillEnv({self.skill!r}).step"
        validation.check_key(owner, key)
        action = validation.check_action(owner, action, self.action_size, self.action_layout)
        positions, theta = self.plan(state, action)
        control = ego_lib.sanitize_action(action)

        def body(carry, inputs):
            st, total = carry
            k, position = inputs
            if self.skill == "constant":
                move = lambda e: ego_lib.bicycle_step(self.config, e, control)
            else:
                move = lambda e: ego_lib.follow_pose(self.config, e, position)
            was_done = st.done
            st, reward, _, _, info = self.env.transition(k, st, move, params)
            out = (
                info["reward_terms"],
                jnp.stack([st.ego.x, st.ego.y, st.ego.heading, st.ego.speed, st.ego.accel]),
                ~was_done,
            )
            return (st, total + reward), out

        keys = jax.random.split(key, self.horizon)
        (state, reward), (terms, executed, active) = jax.lax.scan(
            body, (state, jnp.zeros((), jnp.float32)), (keys, positions)
        )
        terminated, truncated = self.env.end_flags(state)
        info = {
            "reward_terms": {k: v.sum() for k, v in terms.items()},
            "metrics": self.env.metrics(state),
            "crashed": state.crashed,
            "out_of_road": state.out_of_road,
            "arrived": state.arrived,
            "timeout": self.env.timed_out(state),
            "trajectory": positions,
            "executed": executed,
            "theta": theta,
            "sim_steps": jnp.sum(active).astype(jnp.int32),
        }
        return self.observe(state, params), state, reward, terminated, truncated, info


def make_skill_env(
    skill: SkillKind = "paper", horizon: int = 10, name: str = "highway", **overrides: Any
) -> tuple[SkillEnv, Any]:
    """``envs.make(name, **overrides)`` in a ``SkillEnv``. Returns ``(env, params)``.

    ``name`` is any ``envs.registered()`` scenario: "highway", "roundabout", "intersection".
    """
    import envs

    env, params = envs.make(name, **overrides)
    return SkillEnv(env, skill=skill, horizon=horizon), params


def register_gym() -> None:
    """Register ``asap_jax/HighwaySkill-v0`` with Gymnasium (paper skills, vector observation).

    ``import asap_jax`` already does this; the function is kept for code that registered
    explicitly. ``gymnasium.make(SKILL_GYM_ID, skill=..., horizon=..., **env_overrides)`` builds
    a ``SkillEnv`` through ``make_skill_env``.
    """
    from envs.gym_ids import register_env

    register_env(SKILL_GYM_ID, "asap_jax.skill_env:make_skill_env", skill="paper", horizon=10)
