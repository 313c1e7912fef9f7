"""SPiRL's skill prior p(z | s) and the one map between SAC actions and VAE latents.

**Action ↔ latent.** SAC's actor is a tanh-Gaussian: a pre-tanh u ~ N(μ(s), σ(s)) and the
action a = tanh(u) ∈ (-1, 1)^5 that the environment receives. The latent skill is

    z = u = arctanh(a)          (``action_to_latent``; ``latent_to_action`` is tanh)

i.e. the identity in pre-tanh space. With this choice the policy's distribution over z *is*
N(μ, σ), and the prior p(z|s) = N(μ_p(s), σ_p(s)) is an ``asap_jax.agents.networks.Actor`` over
the same pre-tanh space, so the ``prior_kl`` log-ratio of ``asap_jax.agents.sac_losses``,

    log N(u; μ, σ) − log N(u; μ_p, σ_p),   u ~ π(·|s),

is a one-sample estimate of KL(π(z|s) ‖ p(z|s)) over the VAE latent exactly (SPiRL's
regulariser; its expectation is ``gaussian_kl``). Any affine z = c·u + b would do as well (the
Jacobian cancels in the ratio), but c = 1, b = 0 makes the VAE's N(0, I) latent prior the
policy's N(0, I) pre-tanh Gaussian with nothing to keep in step. The only loss: the environment
sees a = tanh(u) in float32, which rounds to ±1 for |u| ≳ 9, so ``action_to_latent`` clips a to
±(1 − 1e-6) and executed latents satisfy |z| ≤ arctanh(1 − 1e-6) ≈ 7.25 — more than 7 standard
deviations of the VAE's latent prior.

**The prior.** An ``Actor`` (same architecture and hidden sizes as the SAC actor it
regularises, so its parameters can be passed as ``prior_actor_params``) fit by maximum
likelihood, min −E log N(u; μ_p(s), σ_p(s)), on (observation, u) pairs where u is the encoder
mean of the demonstration window that starts at that observation (``latent_targets``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from asap_jax.agents import networks
from asap_jax.agents.distribution import gaussian_log_prob
from asap_jax.latent.data import TrajectoryData
from asap_jax.latent.vae import VAEParams, encode, holdout_size
from asap_jax.types import PyTree
from envs import validation
from envs.ego import sanitize_action

ACTION_EPS = 1e-6  # actions are clipped to ±(1 − ACTION_EPS) before arctanh
MAX_LATENT = float(np.arctanh(np.float32(1.0 - ACTION_EPS)))  # ≈ 7.25, the largest |z| executed


def latent_to_action(z: jax.Array) -> jax.Array:
    """The action a = tanh(z) ∈ (-1, 1)^k that stands for the latent z (any shape)."""
    return jnp.tanh(jnp.asarray(z, jnp.float32))


def action_to_latent(action: jax.Array) -> jax.Array:
    """The latent z = arctanh(a) an action stands for (any shape).

    The action is sanitised first (``envs.ego.sanitize_action``: NaN → 0, ±inf → ±1, clipped
    to [-1, 1]) and clipped to ±(1 − 1e-6), so z is finite with |z| ≤ ``MAX_LATENT``.
    """
    a = jnp.clip(sanitize_action(action), -1.0 + ACTION_EPS, 1.0 - ACTION_EPS)
    return jnp.arctanh(a)


def gaussian_kl(
    mu_p: jax.Array, log_std_p: jax.Array, mu_q: jax.Array, log_std_q: jax.Array
) -> jax.Array:
    """KL(N(μ_p, σ_p²) ‖ N(μ_q, σ_q²)) of diagonal Gaussians in nats, summed over the last axis.

        KL = Σ_d [ log σ_q − log σ_p + (σ_p² + (μ_p − μ_q)²) / (2 σ_q²) − ½ ]

    Args:
        mu_p, log_std_p: (..., D) the first distribution (e.g. the policy).
        mu_q, log_std_q: (..., D) the second (e.g. the skill prior); broadcastable.

    Returns:
        (...) the KL divergence, ≥ 0.
    """
    var_ratio = jnp.exp(2.0 * (log_std_p - log_std_q))
    mean_term = (mu_p - mu_q) ** 2 * jnp.exp(-2.0 * log_std_q)
    return jnp.sum(log_std_q - log_std_p + 0.5 * (var_ratio + mean_term) - 0.5, axis=-1)


def latent_targets(vae_params: VAEParams, data: TrajectoryData) -> jax.Array:
    """The pre-tanh targets u = z of the prior: encoder means of (N, T, 4) windows → (N, Z)."""
    traj = jnp.asarray(data.traj, jnp.float32)
    return jax.jit(jax.vmap(lambda tr: encode(vae_params, tr)[0]))(traj)


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """The skill prior's network and its maximum-likelihood training (static, hashable).

    ``architecture`` and ``hidden_sizes`` must be those of the SAC actor the prior regularises
    (``SACConfig.architecture`` / ``hidden_sizes``); ``SAC.init_from`` checks the structure.

    Attributes:
        latent_dim: size of z (the VAE's ``latent_dim``; the SAC action size).
        architecture: ``asap_jax.agents.networks.ARCHITECTURES`` name.
        hidden_sizes: MLP widths for architecture "mlp".
        learning_rate: Adam step size.
        batch_size: pairs per update.
        num_steps: updates in total; a multiple of ``eval_every``.
        eval_every: updates between held-out evaluations (one ``history`` row each).
        holdout_fraction: share of the pairs held out.
    """

    latent_dim: int = 5
    architecture: str = "mlp"
    hidden_sizes: tuple[int, ...] = (256, 256)
    learning_rate: float = 1e-3
    batch_size: int = 256
    num_steps: int = 2000
    eval_every: int = 100
    holdout_fraction: float = 0.1

    def __post_init__(self):
        owner = "PriorConfig"
        validation.check_int(owner, "latent_dim", self.latent_dim, lo=1)
        validation.check_choice(owner, "architecture", self.architecture, networks.ARCHITECTURES)
        hidden = validation.check_int_tuple(owner, "hidden_sizes", self.hidden_sizes, lo=1)
        object.__setattr__(self, "hidden_sizes", hidden)
        validation.check_number(owner, "learning_rate", self.learning_rate, lo=0.0, lo_open=True)
        validation.check_int(owner, "batch_size", self.batch_size, lo=1)
        validation.check_int(owner, "eval_every", self.eval_every, lo=1)
        validation.check_int(owner, "num_steps", self.num_steps, lo=self.eval_every)
        if self.num_steps % self.eval_every:
            raise ValueError(
                f"{owner}.num_steps must be an integer multiple of eval_every "
                f"({self.eval_every}), got {self.num_steps}."
            )
        validation.check_number(
            owner,
            "holdout_fraction",
            self.holdout_fraction,
            lo=0.0,
            hi=1.0,
            lo_open=True,
            hi_open=True,
        )

    def actor(self) -> networks.Actor:
        """The prior's network: the SAC ``Actor`` over ``latent_dim`` pre-tanh actions."""
        return networks.Actor(self.latent_dim, self.architecture, self.hidden_sizes)


def prior_nll(config: PriorConfig, params: PyTree, obs: jax.Array, latents: jax.Array) -> jax.Array:
    """Mean −log N(u; μ_p(s), σ_p(s)) over a batch of (obs (B, ...), u (B, Z)) pairs, nats."""
    mu, log_std = config.actor().apply(params, obs)
    return -jnp.mean(gaussian_log_prob(mu, log_std, latents))


@functools.partial(jax.jit, static_argnums=0)
def train_prior(
    config: PriorConfig, obs: jax.Array, latents: jax.Array, key: jax.Array
) -> tuple[PyTree, dict[str, jax.Array]]:
    """Fit the skill prior by maximum likelihood on (observation, latent) pairs; jitted.

    Args:
        config: settings (static).
        obs: (N, *observation_shape) observations at the windows' starts (float or uint8).
        latents: (N, latent_dim) pre-tanh targets u = z (``latent_targets``).
        key: PRNG key (initialisation, split, minibatches).

    Returns:
        ``(params, history)``: the prior's flax variables with the lowest held-out NLL seen
        (at initialisation or after a history row; the structure ``Actor.init`` returns,
        usable as ``prior_actor_params``), as ``asap_jax.priors`` keeps its best checkpoint,
        and (num_evals,) arrays ``step``, ``train/nll`` and ``eval/nll`` (held out), in nats.

    Raises:
        ValueError: (at trace time) fewer than 2 pairs or latents of another size.
    """
    num = obs.shape[0]
    if num < 2 or latents.shape != (num, config.latent_dim):
        raise ValueError(
            f"train_prior needs at least 2 pairs and latents of shape (N, {config.latent_dim}), "
            f"got obs {obs.shape} and latents {latents.shape}."
        )
    latents = jnp.asarray(latents, jnp.float32)
    init_key, split_key, run_key = jax.random.split(key, 3)
    perm = jax.random.permutation(split_key, num)
    num_val = holdout_size(num, config.holdout_fraction)
    val_obs, val_z = obs[perm[:num_val]], latents[perm[:num_val]]
    train_obs, train_z = obs[perm[num_val:]], latents[perm[num_val:]]
    params = config.actor().init(init_key, obs[:1])
    optimiser = optax.adam(config.learning_rate)

    def update(carry, k):
        params, opt_state = carry
        idx = jax.random.randint(k, (config.batch_size,), 0, num - num_val)
        nll, grads = jax.value_and_grad(prior_nll, argnums=1)(
            config, params, train_obs[idx], train_z[idx]
        )
        updates, opt_state = optimiser.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), nll

    def chunk(carry, k):
        train_carry, best_params, best_nll = carry
        train_carry, nll = jax.lax.scan(update, train_carry, jax.random.split(k, config.eval_every))
        val_nll = prior_nll(config, train_carry[0], val_obs, val_z)
        better = val_nll < best_nll
        best_params = jax.tree.map(
            lambda new, old: jnp.where(better, new, old), train_carry[0], best_params
        )
        row = {"train/nll": jnp.mean(nll), "eval/nll": val_nll}
        return (train_carry, best_params, jnp.minimum(val_nll, best_nll)), row

    num_evals = config.num_steps // config.eval_every
    initial_nll = prior_nll(config, params, val_obs, val_z)
    (_, params, _), history = jax.lax.scan(
        chunk,
        ((params, optimiser.init(params)), params, initial_nll),
        jax.random.split(run_key, num_evals),
    )
    history["step"] = (jnp.arange(num_evals) + 1) * config.eval_every
    return params, history
