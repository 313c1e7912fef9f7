"""The latent-skill environment of TaEc-RL and SPiRL: one action = one decoded VAE skill.

``LatentSkillEnv`` is a ``SkillEnv`` whose action a ∈ [-1, 1]^5 stands for the latent
z = arctanh(a) (``asap_jax.latent.prior.action_to_latent``, the map that makes SAC's
``prior_kl`` the KL over z). ``plan`` decodes z with the trained VAE decoder from the ego's
current speed into T ego-frame states, maps them to the world with ``asap_jax.skills.to_world``
and returns the T positions; ``step`` executes them as every ``SkillEnv`` does: T simulation
steps through ``envs.ego.follow_pose`` inside one ``lax.scan``, the reward summed, the
observation computed once at the end. Decoded trajectories are bicycle rollouts, so each
position is reachable in one step and the executed states equal the decoded ones.

The decoder parameters are a constructor argument and are closed over as constants, so the
environment jits and vmaps like any other; like every wrapper it hashes by identity.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from asap_jax import skills
from asap_jax.latent.prior import action_to_latent
from asap_jax.latent.vae import VAEParams, decode
from asap_jax.skill_env import SkillEnv
from envs import validation

LATENT_SKILL = "latent"
LATENT_LAYOUT = "[z_1, ..., z_k] = tanh(latent)"


class LatentSkillEnv(SkillEnv):
    """VAE-latent skill actions over a control-space scene environment.

    Everything but the action space and ``plan`` is ``SkillEnv``'s (and through it
    the scene's). ``skill`` is ``"latent"``; ``horizon`` is the VAE's T.

    Args:
        env: the control-space scene environment (``envs.make("highway")`` or a wrapper).
        vae_params: the trained VAE (``asap_jax.latent.vae.VAEParams``); only its decoder is
            used. Its ``dt`` must equal the environment's and its speed limit must not exceed
            the ego's.

    Raises:
        ValueError: another type of parameters, or kinematics that do not fit the environment.
    """

    def __init__(self, env: Any, vae_params: VAEParams):
        validation.check_type("LatentSkillEnv", "vae_params", vae_params, VAEParams)
        config = vae_params.config
        # SkillEnv validates its own skill kinds; "paper" passes its checks (any horizon) and
        # is replaced at once: ``SkillEnv.step`` executes any non-"constant" plan through
        # ``follow_pose``, and the action size and layout are overridden here.
        super().__init__(env, skill="paper", horizon=config.horizon)
        self.skill = LATENT_SKILL
        if config.dt != env.config.dt:
            raise ValueError(
                f"LatentSkillEnv: the VAE decodes steps of dt = {config.dt} s but the "
                f"environment steps dt = {env.config.dt} s; train the VAE with "
                "VAEConfig.for_env(env.config)."
            )
        if config.max_speed > env.config.ego_max_speed:
            raise ValueError(
                f"LatentSkillEnv: the VAE's speed limit ({config.max_speed} m/s) exceeds the "
                f"ego's ({env.config.ego_max_speed} m/s); train it with "
                "VAEConfig.for_env(env.config)."
            )
        self.vae_params = vae_params

    @property
    def action_size(self) -> int:
        """The VAE's latent size (5 in the original)."""
        return self.vae_params.config.latent_dim

    @property
    def action_layout(self) -> str:
        """What the action components stand for (quoted by shape errors)."""
        return LATENT_LAYOUT

    def plan(self, state: Any, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The decoded skill an action stands for, from the current ego state.

        Args:
            state: the scene state (its ``ego`` is the skill's start state).
            action: (latent_dim,) action in [-1, 1] (sanitised: clipped, non-finite → 0/±1).

        Returns:
            ``(positions, z)``: (T, 2) world positions in m and the (latent_dim,) latent.
        """
        z = action_to_latent(action)
        ego = state.ego
        local = decode(self.vae_params, z, ego.speed)  # (T, 4) ego frame
        world = skills.to_world(local, jnp.stack([ego.x, ego.y]), ego.heading)
        return world[:, :2], z


def make_latent_skill_env(
    vae_params: VAEParams, name: str = "highway", **overrides: Any
) -> tuple[LatentSkillEnv, Any]:
    """``envs.make(name, **overrides)`` in a ``LatentSkillEnv``. Returns ``(env, params)``."""
    import envs

    env, params = envs.make(name, **overrides)
    return LatentSkillEnv(env, vae_params), params
