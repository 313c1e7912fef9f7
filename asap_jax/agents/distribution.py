"""The actors' action distribution: a diagonal Gaussian, squashed by tanh for SAC.

With u ~ N(μ, σ) the pre-tanh sample and a = tanh(u) the action,

    log π(a|s) = log N(u; μ, σ) − Σ_d log(1 − tanh(u_d)² + 1e−6)

The 1e−6 inside the logarithm is the released ASAP-RL code's (DI-engine 0.2.3); it is part of
the losses the project reproduces, so the exact log-determinant of tanh is not used.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

TANH_EPS = 1e-6  # the release's epsilon inside log(1 − tanh² + eps)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def gaussian_log_prob(mu: jax.Array, log_std: jax.Array, u: jax.Array) -> jax.Array:
    """log N(u; μ, exp(log_std)) summed over the last axis. Shapes (..., A) → (...)."""
    z = (u - mu) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - _HALF_LOG_2PI, axis=-1)


def tanh_log_prob(mu: jax.Array, log_std: jax.Array, u: jax.Array) -> jax.Array:
    """log π(tanh(u)) of the tanh-Gaussian from the pre-tanh sample u; (..., A) → (...)."""
    correction = jnp.sum(jnp.log(1.0 - jnp.tanh(u) ** 2 + TANH_EPS), axis=-1)
    return gaussian_log_prob(mu, log_std, u) - correction


def log_prob(
    mu: jax.Array, log_std: jax.Array, action: jax.Array, *, pre_tanh: bool = False
) -> jax.Array:
    """Log-likelihood of a given action under the actor's tanh-Gaussian; (..., A) → (...).

    For supervised actor pretraining on recovered skills.

    Args:
        mu, log_std: the actor's outputs (see `SAC.actor_distribution`).
        action: a squashed action in (−1, 1), or the pre-tanh value if `pre_tanh`.
        pre_tanh: if True, return the Gaussian log-density of the pre-tanh value (no tanh
            correction), which is the release's pretraining target space.
    """
    if pre_tanh:
        return gaussian_log_prob(mu, log_std, action)
    u = jnp.arctanh(jnp.clip(action, -1.0 + TANH_EPS, 1.0 - TANH_EPS))
    return tanh_log_prob(mu, log_std, u)


def sample_pre_tanh(mu: jax.Array, log_std: jax.Array, key: jax.Array) -> jax.Array:
    """Reparameterised pre-tanh sample u = μ + σ ε, ε ~ N(0, I); shapes (..., A)."""
    return mu + jnp.exp(log_std) * jax.random.normal(key, mu.shape)
