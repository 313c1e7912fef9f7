"""SAC's three losses as plain functions (the release's, reference §7.2).

With a ~ π(·|s) the tanh-Gaussian and u its pre-tanh sample (`asap_jax.agents.distribution`):

    y           = r + γ (1 − terminated) (min_i Q'_i(s', a') − α log π(a'|s')),  a' ~ π(·|s')
    L_critic    = Σ_i mean((Q_i(s, a) − y)²)                  (no ½, summed over both critics)
    L_actor     = mean(α log π(ã|s) − min_i Q_i(s, ã)),   ã ~ π(·|s) reparameterised
    L_alpha     = −mean(log α · stop_gradient(log π(ã|s) + H_target))

With `prior_kl`, log π is replaced everywhere by the log-ratio
log N(u; μ, σ) − log N(u; μ_prior, σ_prior) to a frozen prior actor (the tanh terms cancel).

With a shared-encoder architecture (`networks.shares_encoder`, DrQ-v2's update) the critics'
encoder φ is the only one trained: z = φ(s) carries the critic gradient, z' = φ(s') is a
constant, the target critics are heads on z', and the actor's heads read z and z' through a
stop-gradient. The actor step reuses the z of the critic step (as DrQ-v2 does), so one update
runs the encoder forward twice and backward once.

Each loss is differentiable in its first argument and can be called on its own, e.g. to inspect
a critic's TD error on a batch.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from asap_jax.agents import networks
from asap_jax.agents.distribution import gaussian_log_prob, sample_pre_tanh, tanh_log_prob
from asap_jax.types import PyTree, Transition


class SACLosses(NamedTuple):
    """The losses of one SAC (see `make_losses`).

    Attributes:
        sample: ``(actor_params, prior_params, obs (B, ...), key, feature=None) -> (action (B,
            A), logp (B,))``, a reparameterised action and its log π (or the log-ratio to the
            prior); a shared feature (B, F) replaces the actor's own encoder.
        critic_loss: ``(critic_params, target_critic_params, actor_params, prior_params, alpha,
            batch, key) -> (loss, (q (2, B), target (B,), feature))``; ``feature`` is the
            detached shared feature of ``batch.obs`` (B, F), or None without a shared encoder.
        actor_loss: ``(actor_params, prior_params, critic_params, alpha, obs, key,
            feature=None) -> (loss, logp (B,))``; pass the critic loss's ``feature``.
        alpha_loss: ``(log_alpha, logp (B,)) -> loss``; ``logp`` is treated as a constant.
    """

    sample: Callable[..., tuple[jax.Array, jax.Array]]
    critic_loss: Callable[..., tuple[jax.Array, tuple[jax.Array, jax.Array, jax.Array | None]]]
    actor_loss: Callable[..., tuple[jax.Array, jax.Array]]
    alpha_loss: Callable[[jax.Array, jax.Array], jax.Array]


def make_losses(
    actor: networks.Actor,
    critic: networks.TwinCritic,
    *,
    gamma: float,
    target_entropy: float,
    prior_kl: bool,
) -> SACLosses:
    """SAC's losses for the given networks.

    Args:
        actor: the tanh-Gaussian actor module (outputs μ, log σ).
        critic: the twin critic module (outputs Q of shape (2, B)).
        gamma: discount per decision.
        target_entropy: H_target of the temperature loss (−action_size by default in SAC).
        prior_kl: use the log-ratio to a frozen prior actor in place of log π.

    Returns:
        `SACLosses`.
    """

    shared = networks.shares_encoder(actor.architecture)
    if shared != networks.shares_encoder(critic.architecture):
        raise ValueError(
            f"actor architecture {actor.architecture!r} and critic architecture "
            f"{critic.architecture!r} disagree on sharing an encoder"
        )

    def sample(
        actor_params: PyTree,
        prior_params: PyTree,
        obs: jax.Array,
        key: jax.Array,
        feature: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        mu, log_std = actor.apply(actor_params, obs, feature)
        u = sample_pre_tanh(mu, log_std, key)
        if prior_kl:
            prior_mu, prior_log_std = jax.lax.stop_gradient(actor.apply(prior_params, obs))
            logp = gaussian_log_prob(mu, log_std, u) - gaussian_log_prob(prior_mu, prior_log_std, u)
        else:
            logp = tanh_log_prob(mu, log_std, u)
        return jnp.tanh(u), logp

    def soft_target(
        critic_params: PyTree,
        target_critic_params: PyTree,
        actor_params: PyTree,
        prior_params: PyTree,
        alpha: jax.Array,
        batch: Transition,
        key: jax.Array,
    ) -> jax.Array:
        """y (B,) from the online actor's a' ~ π(·|s') and the target critics; no gradient."""
        if shared:
            next_feature = jax.lax.stop_gradient(networks.encode(critic_params, batch.next_obs))
            next_action, next_logp = sample(
                actor_params, prior_params, batch.next_obs, key, next_feature
            )
            next_q = critic.apply(target_critic_params, None, next_action, next_feature)
        else:
            next_action, next_logp = sample(actor_params, prior_params, batch.next_obs, key)
            next_q = critic.apply(target_critic_params, batch.next_obs, next_action)
        soft_next_v = jnp.min(next_q, axis=0) - alpha * next_logp
        target = batch.reward + gamma * (1.0 - batch.terminated) * soft_next_v
        return jax.lax.stop_gradient(target)

    def critic_loss(
        critic_params: PyTree,
        target_critic_params: PyTree,
        actor_params: PyTree,
        prior_params: PyTree,
        alpha: jax.Array,
        batch: Transition,
        key: jax.Array,
    ) -> tuple[jax.Array, tuple[jax.Array, jax.Array, jax.Array | None]]:
        target = soft_target(
            critic_params, target_critic_params, actor_params, prior_params, alpha, batch, key
        )
        if shared:
            feature = networks.encode(critic_params, batch.obs)
            q = critic.apply(critic_params, None, batch.action, feature)  # (2, B)
            feature = jax.lax.stop_gradient(feature)
        else:
            feature = None
            q = critic.apply(critic_params, batch.obs, batch.action)  # (2, B)
        return jnp.sum(jnp.mean((q - target[None]) ** 2, axis=1)), (q, target, feature)

    def actor_loss(
        actor_params: PyTree,
        prior_params: PyTree,
        critic_params: PyTree,
        alpha: jax.Array,
        obs: jax.Array,
        key: jax.Array,
        feature: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        if shared and feature is None:
            feature = jax.lax.stop_gradient(networks.encode(critic_params, obs))
        new_action, logp = sample(actor_params, prior_params, obs, key, feature)
        q_new = jnp.min(critic.apply(critic_params, obs, new_action, feature), axis=0)
        return jnp.mean(alpha * logp - q_new), logp

    def alpha_loss(log_alpha: jax.Array, logp: jax.Array) -> jax.Array:
        return -jnp.mean(log_alpha * (jax.lax.stop_gradient(logp) + target_entropy))

    return SACLosses(sample, critic_loss, actor_loss, alpha_loss)
