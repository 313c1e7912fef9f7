"""PPO with GAE for continuous actions in [−1, 1] (the control-space baseline, reference §9).

The policy is a diagonal Gaussian over a raw action u; the environment receives tanh(u)
(`action_squash="tanh"`) or clip(u, −1, 1) (`"clip"`). The rollout stores u, so the
probability ratio uses the Gaussian densities only: the tanh Jacobian depends on u alone and
cancels in π_new(u)/π_old(u).

    ratio    = exp(log π_θ(u|s) − log π_old(u|s))
    L_policy = −mean(min(ratio · Â, clip(ratio, 1 − ε, 1 + ε) · Â))
    L_value  = ½ mean((V − R)²), or ½ mean(max((V − R)², (V_clip − R)²)) with value clipping
    L        = L_policy + vf_coef · L_value − ent_coef · H[π]

Advantages Â come from GAE(γ, λ) over the rollout; epochs × minibatches run in `lax.scan`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from asap_jax.agents import networks
from asap_jax.agents.distribution import gaussian_log_prob
from asap_jax.types import Metrics, PyTree
from envs import validation

ACTION_SQUASHES = ("tanh", "clip")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Static PPO settings; defaults follow the release's control-space baseline (§9).

    Attributes:
        learning_rate: Adam learning rate.
        num_epochs: passes over each rollout.
        minibatch_size: transitions per gradient step; must divide num_envs × rollout_steps.
        gamma, gae_lambda: discount and GAE λ.
        clip_eps: PPO ratio clipping ε.
        value_clip_eps: clip the value update to ± this around the rollout's values (None: off).
        vf_coef, ent_coef: value-loss and entropy-bonus weights.
        max_grad_norm: global gradient-norm clip (the release's `grad_clip_value` 10).
        normalize_advantages: standardise Â per minibatch.
        action_squash: "tanh" or "clip" to map the Gaussian sample into [−1, 1].
        architecture, hidden_sizes: networks (see `asap_jax.agents.networks`).
    """

    learning_rate: float = 3e-4
    num_epochs: int = 2
    minibatch_size: int = 64
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    value_clip_eps: float | None = None
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 10.0
    normalize_advantages: bool = True
    action_squash: str = "tanh"
    architecture: str = "mlp"
    hidden_sizes: tuple[int, ...] = (64, 64)

    def __post_init__(self):
        owner = "PPOConfig"
        num = functools.partial(validation.check_number, owner)
        num("learning_rate", self.learning_rate, lo=0.0, lo_open=True)
        for name in ("num_epochs", "minibatch_size"):
            validation.check_int(owner, name, getattr(self, name), lo=1)
        for name in ("gamma", "gae_lambda"):
            num(name, getattr(self, name), lo=0.0, hi=1.0)
        num("clip_eps", self.clip_eps, lo=0.0, lo_open=True)
        num("value_clip_eps", self.value_clip_eps, lo=0.0, lo_open=True, allow_none=True)
        num("vf_coef", self.vf_coef, lo=0.0)
        num("ent_coef", self.ent_coef, lo=0.0)
        num("max_grad_norm", self.max_grad_norm, lo=0.0, lo_open=True)
        validation.check_bool(owner, "normalize_advantages", self.normalize_advantages)
        validation.check_choice(owner, "action_squash", self.action_squash, ACTION_SQUASHES)
        validation.check_choice(owner, "architecture", self.architecture, networks.ARCHITECTURES)
        hidden = validation.check_int_tuple(owner, "hidden_sizes", self.hidden_sizes, lo=1)
        object.__setattr__(self, "hidden_sizes", hidden)


@struct.dataclass
class PPOState:
    """PPO learner state: params {"actor", "value"}, Adam state, update counter."""

    params: PyTree
    opt_state: PyTree
    num_updates: jax.Array


class PPOBatch(NamedTuple):
    """A flattened rollout, leading axis N = rollout_steps × num_envs.

    Attributes:
        obs: (N, *obs_shape) observations.
        raw_action: (N, A) Gaussian samples u before squashing.
        log_prob: (N,) log π_old(u|s).
        value: (N,) V_old(s).
        advantage: (N,) GAE advantages.
        target: (N,) value targets Â + V_old.
    """

    obs: jax.Array
    raw_action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    advantage: jax.Array
    target: jax.Array


class PPO(NamedTuple):
    """PPO as a bundle of pure functions (see `make_ppo`)."""

    config: PPOConfig
    obs_shape: tuple[int, ...]
    obs_dtype: Any
    action_size: int
    init: Callable[[jax.Array], PPOState]
    act: Callable[[PyTree, jax.Array, jax.Array, bool], jax.Array]
    sample: Callable[[PyTree, jax.Array, jax.Array], tuple[jax.Array, ...]]
    value: Callable[[PyTree, jax.Array], jax.Array]
    update: Callable[[PPOState, PPOBatch, jax.Array], tuple[PPOState, Metrics]]
    policy_params: Callable[[PPOState], PyTree]


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    dones: jax.Array,
    last_value: jax.Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation over a time-major rollout.

    δ_t = r_t + γ (1 − d_t) V_{t+1} − V_t,   Â_t = δ_t + γ λ (1 − d_t) Â_{t+1}.

    Args:
        rewards: (T, N) rewards r_t.
        values: (T, N) V(s_t).
        dones: (T, N) 1 where the episode ended at step t (s_{t+1} belongs to a new episode).
        last_value: (N,) V(s_T) of the observation after the rollout.
        gamma, gae_lambda: discount and λ.

    Returns:
        advantages (T, N) and value targets (T, N) = advantages + values.
    """
    dones = dones.astype(jnp.float32)

    def backward(carry, step):
        gae, next_value = carry
        reward, value, done = step
        delta = reward + gamma * (1.0 - done) * next_value - value
        gae = delta + gamma * gae_lambda * (1.0 - done) * gae
        return (gae, value), gae

    _, advantages = jax.lax.scan(
        backward, (jnp.zeros_like(last_value), last_value), (rewards, values, dones), reverse=True
    )
    return advantages, advantages + values


def make_ppo(
    config: PPOConfig, obs_shape: tuple[int, ...], obs_dtype: Any, action_size: int
) -> PPO:
    """Builds PPO for observations of `obs_shape`/`obs_dtype` and `action_size` actions."""
    obs_shape = tuple(int(d) for d in obs_shape)
    if action_size < 1:
        raise ValueError(f"action_size={action_size} must be >= 1")
    networks.validate_architecture(config.architecture, obs_shape)
    actor = networks.Actor(action_size, config.architecture, config.hidden_sizes)
    value_net = networks.ValueNetwork(config.architecture, config.hidden_sizes)
    optimizer = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate)
    )

    def squash(u: jax.Array) -> jax.Array:
        return jnp.tanh(u) if config.action_squash == "tanh" else jnp.clip(u, -1.0, 1.0)

    def check_obs(obs: jax.Array) -> None:
        if tuple(obs.shape[1:]) != obs_shape:
            raise ValueError(
                f"PPO expects observations of shape (batch, *{obs_shape}), got {obs.shape}"
            )

    def init(key: jax.Array) -> PPOState:
        actor_key, value_key = jax.random.split(key)
        dummy = jnp.zeros((1, *obs_shape), obs_dtype)
        params = {"actor": actor.init(actor_key, dummy), "value": value_net.init(value_key, dummy)}
        return PPOState(
            params=params, opt_state=optimizer.init(params), num_updates=jnp.zeros((), jnp.int32)
        )

    def act(
        params: PyTree, obs: jax.Array, key: jax.Array, deterministic: bool = False
    ) -> jax.Array:
        """Env actions (B, A) in [−1, 1]; squash(μ) when `deterministic`."""
        check_obs(obs)
        mu, log_std = actor.apply(params["actor"], obs)
        if deterministic:
            return squash(mu)
        return squash(mu + jnp.exp(log_std) * jax.random.normal(key, mu.shape))

    def sample(
        params: PyTree, obs: jax.Array, key: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """(env action (B, A), raw u (B, A), log π(u|s) (B,), V(s) (B,)) for a rollout step."""
        check_obs(obs)
        mu, log_std = actor.apply(params["actor"], obs)
        u = mu + jnp.exp(log_std) * jax.random.normal(key, mu.shape)
        return (
            squash(u),
            u,
            gaussian_log_prob(mu, log_std, u),
            value_net.apply(params["value"], obs),
        )

    def value(params: PyTree, obs: jax.Array) -> jax.Array:
        check_obs(obs)
        return value_net.apply(params["value"], obs)

    def loss_fn(params: PyTree, mb: PPOBatch) -> tuple[jax.Array, Metrics]:
        mu, log_std = actor.apply(params["actor"], mb.obs)
        logp = gaussian_log_prob(mu, log_std, mb.raw_action)
        log_ratio = logp - mb.log_prob
        ratio = jnp.exp(log_ratio)
        adv = mb.advantage
        if config.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        clipped_ratio = jnp.clip(ratio, 1.0 - config.clip_eps, 1.0 + config.clip_eps)
        policy_loss = -jnp.mean(jnp.minimum(ratio * adv, clipped_ratio * adv))
        v = value_net.apply(params["value"], mb.obs)
        value_err = (v - mb.target) ** 2
        if config.value_clip_eps is not None:
            v_clipped = mb.value + jnp.clip(
                v - mb.value, -config.value_clip_eps, config.value_clip_eps
            )
            value_err = jnp.maximum(value_err, (v_clipped - mb.target) ** 2)
        value_loss = 0.5 * jnp.mean(value_err)
        entropy = jnp.mean(jnp.sum(log_std + 0.5 + 0.5 * math.log(2.0 * math.pi), axis=-1))
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * entropy
        return loss, {
            "policy_loss": policy_loss,
            "value_loss": value_loss,
            "entropy": entropy,
            # k3 estimator of KL(π_old || π_new), low variance and ≥ 0
            "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
            "clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > config.clip_eps).astype(jnp.float32)),
        }

    def update(state: PPOState, batch: PPOBatch, key: jax.Array) -> tuple[PPOState, Metrics]:
        """num_epochs × (N / minibatch_size) Adam steps on a flattened rollout of N steps."""
        check_obs(batch.obs)
        n = batch.obs.shape[0]
        chex.assert_shape(batch.raw_action, (n, action_size))
        chex.assert_shape([batch.log_prob, batch.value, batch.advantage, batch.target], (n,))
        if n % config.minibatch_size:
            raise ValueError(
                f"rollout of {n} transitions is not divisible by PPOConfig.minibatch_size="
                f"{config.minibatch_size}; change num_envs × rollout_steps or minibatch_size"
            )
        num_minibatches = n // config.minibatch_size

        def epoch(carry, epoch_key):
            params, opt_state = carry
            perm = jax.random.permutation(epoch_key, n)
            minibatches = jax.tree.map(
                lambda x: x[perm].reshape((num_minibatches, config.minibatch_size, *x.shape[1:])),
                batch,
            )

            def step(carry, mb):
                params, opt_state = carry
                (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, mb)
                updates, opt_state = optimizer.update(grads, opt_state, params)
                metrics["grad_norm"] = optax.tree.norm(grads)
                return (optax.apply_updates(params, updates), opt_state), metrics

            return jax.lax.scan(step, (params, opt_state), minibatches)

        (params, opt_state), metrics = jax.lax.scan(
            epoch, (state.params, state.opt_state), jax.random.split(key, config.num_epochs)
        )
        new_state = PPOState(
            params=params,
            opt_state=opt_state,
            num_updates=state.num_updates + config.num_epochs * num_minibatches,
        )
        return new_state, jax.tree.map(jnp.mean, metrics)

    return PPO(
        config=config,
        obs_shape=obs_shape,
        obs_dtype=obs_dtype,
        action_size=int(action_size),
        init=init,
        act=act,
        sample=sample,
        value=value,
        update=update,
        policy_params=lambda state: state.params,
    )
