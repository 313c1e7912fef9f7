"""Soft Actor-Critic as released with ASAP-RL (DI-engine 0.2.3 `SACPolicy` / `PriorSAC`).

The losses (reference §7.2) are in `asap_jax.agents.sac_losses`, the tanh-Gaussian in
`asap_jax.agents.distribution`. One update: critic step → actor step (against the updated
critics) → α step → Polyak targets θ' ← (1 − τ) θ' + τ θ. With `prior_kl`, log π is the
log-ratio to a frozen prior actor (SPiRL-style KL). With `freeze_actor_updates = N`, the first N
updates leave the actor, α and their optimiser states untouched while the critics train (critic
pretraining, reference §7.3).

With a shared-encoder architecture (`"patch"`) the critics' encoder is the only one trained (by
the critic loss), the actor's copy of it is refreshed after every update, and the encoder is
frozen together with the actor: while `freeze_actor_updates` holds, the critics' heads learn on
the actor's own features, so a pretrained actor sees the features it was trained on.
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
import numpy as np
import optax
from flax import struct

from asap_jax.agents import networks
from asap_jax.agents.distribution import sample_pre_tanh
from asap_jax.agents.sac_losses import SACLosses, make_losses
from asap_jax.types import Metrics, PyTree, Transition
from envs import validation


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Static SAC settings; defaults are the release's (reference §7.2).

    Attributes:
        gamma: discount per decision (per skill in the skill-space env).
        tau: Polyak rate of the target critics, applied every update.
        actor_lr, critic_lr, alpha_lr: Adam learning rates.
        init_alpha: initial temperature α (learned in log space).
        target_entropy: entropy target; None means −action_size.
        architecture: "mlp" (vector obs), "patch" (fast images, one encoder shared by actor
            and critics), "light" (a small CNN per network) or "paper" (§7.1 ConvQAC).
        hidden_sizes: MLP widths for architecture "mlp".
        freeze_actor_updates: for the first N updates, only the critics learn.
        prior_kl: replace log π by the log-ratio to a frozen prior actor (needs prior params in
            the state, see `SAC.init_from`).
        max_grad_norm: optional global-norm gradient clipping (None = off, as released).
        train_encoder: with a shared encoder, the critic loss trains it once
            ``freeze_actor_updates`` is over (DrQ-v2's update). False keeps it as the actor
            was pretrained for the whole run, so only the heads learn.
    """

    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    init_alpha: float = 0.2
    target_entropy: float | None = None
    architecture: str = "mlp"
    hidden_sizes: tuple[int, ...] = (256, 256)
    freeze_actor_updates: int = 0
    prior_kl: bool = False
    max_grad_norm: float | None = None
    train_encoder: bool = True

    def __post_init__(self):
        owner = "SACConfig"
        num = functools.partial(validation.check_number, owner)
        num("gamma", self.gamma, lo=0.0, hi=1.0)
        num("tau", self.tau, lo=0.0, hi=1.0, lo_open=True)
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
            num(name, getattr(self, name), lo=0.0, lo_open=True)
        num("target_entropy", self.target_entropy, allow_none=True)
        validation.check_choice(owner, "architecture", self.architecture, networks.ARCHITECTURES)
        hidden = validation.check_int_tuple(owner, "hidden_sizes", self.hidden_sizes, lo=1)
        object.__setattr__(self, "hidden_sizes", hidden)
        validation.check_int(owner, "freeze_actor_updates", self.freeze_actor_updates, lo=0)
        validation.check_bool(owner, "prior_kl", self.prior_kl)
        num("max_grad_norm", self.max_grad_norm, lo=0.0, lo_open=True, allow_none=True)
        validation.check_bool(owner, "train_encoder", self.train_encoder)


@struct.dataclass
class SACState:
    """Everything one SAC learner owns; a pytree (vmappable over seeds, checkpointable).

    Attributes:
        actor_params, critic_params, target_critic_params: flax params (critic params carry a
            leading axis of size 2, one slice per critic).
        log_alpha: () float32, log temperature.
        actor_opt_state, critic_opt_state, alpha_opt_state: Adam states.
        prior_actor_params: frozen prior actor params for `prior_kl`, else None.
        num_updates: () int32, updates done so far (drives `freeze_actor_updates`).
    """

    actor_params: PyTree
    critic_params: PyTree
    target_critic_params: PyTree
    log_alpha: jax.Array
    actor_opt_state: PyTree
    critic_opt_state: PyTree
    alpha_opt_state: PyTree
    prior_actor_params: PyTree
    num_updates: jax.Array


class SAC(NamedTuple):
    """SAC as a bundle of pure functions (see `make_sac`)."""

    config: SACConfig
    obs_shape: tuple[int, ...]
    obs_dtype: Any
    action_size: int
    init: Callable[[jax.Array], SACState]
    init_from: Callable[..., SACState]
    act: Callable[[PyTree, jax.Array, jax.Array, bool], jax.Array]
    update: Callable[[SACState, Transition, jax.Array], tuple[SACState, Metrics]]
    actor_distribution: Callable[[PyTree, jax.Array], tuple[jax.Array, jax.Array]]
    q_values: Callable[[PyTree, jax.Array, jax.Array], jax.Array]
    policy_params: Callable[[SACState], PyTree]
    actor: networks.Actor
    critic: networks.TwinCritic
    losses: SACLosses


def _adam(lr: float, max_grad_norm: float | None) -> optax.GradientTransformation:
    if max_grad_norm is None:
        return optax.adam(lr)
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(lr))


def _apply(
    optimiser: optax.GradientTransformation, grads: PyTree, opt_state: PyTree, params: PyTree
) -> tuple[PyTree, PyTree]:
    """One optimiser step: (new params, new optimiser state)."""
    updates, opt_state = optimiser.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def _check_like(name: str, given: PyTree, fresh: PyTree) -> None:
    """Raises ValueError unless `given` has the structure and leaf shapes of `fresh`."""
    if jax.tree.structure(given) != jax.tree.structure(fresh):
        raise ValueError(
            f"{name} does not match this SAC's network structure (architecture/hidden sizes?): "
            f"got {jax.tree.structure(given)}, expected {jax.tree.structure(fresh)}"
        )
    for (path, g), f in zip(
        jax.tree_util.tree_leaves_with_path(given), jax.tree.leaves(fresh), strict=True
    ):
        if np.shape(g) != np.shape(f):
            raise ValueError(
                f"{name}{jax.tree_util.keystr(path)} has shape {np.shape(g)}, expected "
                f"{np.shape(f)} (observation shape / action size / architecture differ?)"
            )


def make_sac(
    config: SACConfig, obs_shape: tuple[int, ...], obs_dtype: Any, action_size: int
) -> SAC:
    """Builds SAC for observations of `obs_shape`/`obs_dtype` and `action_size` actions.

    Args:
        config: static SAC settings.
        obs_shape: one observation's shape, e.g. (obs_dim,) or (H, W, C).
        obs_dtype: float32 or uint8.
        action_size: number of action dimensions (actions in [−1, 1]).

    Returns:
        `SAC` whose functions are pure and jittable; observations carry a leading batch axis.
    """
    obs_shape = tuple(int(d) for d in obs_shape)
    if action_size < 1:
        raise ValueError(f"action_size={action_size} must be >= 1")
    networks.validate_architecture(config.architecture, obs_shape)
    actor = networks.Actor(action_size, config.architecture, config.hidden_sizes)
    critic = networks.TwinCritic(config.architecture, config.hidden_sizes)
    actor_opt = _adam(config.actor_lr, config.max_grad_norm)
    critic_opt = _adam(config.critic_lr, config.max_grad_norm)
    alpha_opt = optax.adam(config.alpha_lr)
    target_entropy = (
        -float(action_size) if config.target_entropy is None else float(config.target_entropy)
    )
    shared = networks.shares_encoder(config.architecture)
    target_of = networks.heads_only if shared else (lambda params: params)
    losses = make_losses(
        actor,
        critic,
        gamma=config.gamma,
        target_entropy=target_entropy,
        prior_kl=config.prior_kl,
    )

    def check_obs(obs: jax.Array) -> None:
        if tuple(obs.shape[1:]) != obs_shape:
            raise ValueError(
                f"SAC expects observations of shape (batch, *{obs_shape}), got {obs.shape}"
            )

    def actor_distribution(actor_params: PyTree, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(B, *obs_shape) → mu, log_std, each (B, action_size), of the pre-tanh Gaussian."""
        check_obs(obs)
        return actor.apply(actor_params, obs)

    def q_values(critic_params: PyTree, obs: jax.Array, action: jax.Array) -> jax.Array:
        """Twin Q values (2, B) of (obs (B, ...), action (B, A))."""
        check_obs(obs)
        return critic.apply(critic_params, obs, action)

    def act(
        actor_params: PyTree, obs: jax.Array, key: jax.Array, deterministic: bool = False
    ) -> jax.Array:
        """Actions (B, A) in (−1, 1): tanh of a sample, or tanh(μ) when `deterministic`."""
        mu, log_std = actor_distribution(actor_params, obs)
        if deterministic:
            return jnp.tanh(mu)
        return jnp.tanh(sample_pre_tanh(mu, log_std, key))

    def init(key: jax.Array) -> SACState:
        """Fresh networks, optimisers, α = init_alpha."""
        return init_from(key)

    def init_from(
        key: jax.Array,
        actor_params: PyTree | None = None,
        critic_params: PyTree | None = None,
        target_critic_params: PyTree | None = None,
        prior_actor_params: PyTree | None = None,
    ) -> SACState:
        """Initial state from given networks (double initialisation, reference §7.3).

        Networks not given are freshly initialised; the target critics default to the given
        critics (their heads, with a shared encoder); optimiser states are fresh, log α restarts
        at log(init_alpha) and the update counter at 0 (so `freeze_actor_updates` counts from
        this state).

        Args:
            key: PRNG key for the networks that are not given.
            actor_params: e.g. from supervised actor pretraining.
            critic_params: e.g. from critic pretraining (a SACState's `critic_params`).
            target_critic_params: defaults to `critic_params` when that is given.
            prior_actor_params: frozen prior for `prior_kl` (required then; ignored otherwise).

        With a shared encoder the critics' encoder is the shared one: given critics pass theirs
        to the actor; otherwise the critics start from the given (or fresh) actor's encoder.
        """
        actor_key, critic_key = jax.random.split(key)
        dummy_obs = jnp.zeros((1, *obs_shape), obs_dtype)
        dummy_action = jnp.zeros((1, action_size), jnp.float32)
        fresh_actor = actor.init(actor_key, dummy_obs)
        fresh_critic = critic.init(critic_key, dummy_obs, dummy_action)
        if actor_params is None:
            actor_params = fresh_actor
        _check_like("actor_params", actor_params, fresh_actor)
        critic_given = critic_params is not None
        if critic_params is None:
            critic_params = fresh_critic
        _check_like("critic_params", critic_params, fresh_critic)
        if shared:
            if critic_given:
                actor_params = networks.with_encoder(actor_params, critic_params)
            else:
                critic_params = networks.with_encoder(critic_params, actor_params)
        if target_critic_params is None:
            target_critic_params = target_of(critic_params)
        _check_like("target_critic_params", target_critic_params, target_of(fresh_critic))
        if config.prior_kl:
            if prior_actor_params is None:
                raise ValueError(
                    "SACConfig.prior_kl=True needs the frozen prior actor: build the state with "
                    "sac.init_from(key, ..., prior_actor_params=pretrained_actor_params)"
                )
            _check_like("prior_actor_params", prior_actor_params, fresh_actor)
        else:
            prior_actor_params = None
        log_alpha = jnp.asarray(math.log(config.init_alpha), jnp.float32)
        return SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target_critic_params,
            log_alpha=log_alpha,
            actor_opt_state=actor_opt.init(actor_params),
            critic_opt_state=critic_opt.init(critic_params),
            alpha_opt_state=alpha_opt.init(log_alpha),
            prior_actor_params=prior_actor_params,
            num_updates=jnp.zeros((), jnp.int32),
        )

    def update(state: SACState, batch: Transition, key: jax.Array) -> tuple[SACState, Metrics]:
        """One SAC gradient update on a batch of B transitions.

        Args:
            state: learner state.
            batch: `Transition` with leading axis B: obs (B, *obs_shape), action (B, A),
                reward (B,), next_obs (B, *obs_shape), terminated (B,) in {0, 1}.
            key: PRNG key.

        Returns:
            New state and scalar metrics: critic_loss, actor_loss, alpha_loss, alpha, entropy
            (−mean log π of fresh actions), q_mean (mean Q of batch actions), target_q_mean,
            actor_frozen (1 while `freeze_actor_updates` holds the actor).
        """
        check_obs(batch.obs)
        if batch.action.shape[1:] != (action_size,):
            raise ValueError(
                f"batch.action has shape {batch.action.shape}, expected (batch, {action_size})"
            )
        num = batch.obs.shape[0]
        chex.assert_shape([batch.reward, batch.terminated], (num,))
        chex.assert_equal_shape([batch.obs, batch.next_obs])
        next_key, actor_key = jax.random.split(key)
        alpha = jnp.exp(state.log_alpha)
        prior = state.prior_actor_params
        # Critic pretraining: actor, α and their Adam moments stay as they were.
        frozen = state.num_updates < config.freeze_actor_updates

        def keep_if_frozen(new: PyTree, old: PyTree) -> PyTree:
            return jax.tree.map(lambda n, o: jnp.where(frozen, o, n), new, old)

        # 1. critic step against the soft target from the online actor's a' ~ π(·|s').
        critic_in = state.critic_params
        if shared and not config.train_encoder:
            # A kept encoder gets no gradient: XLA drops its backward pass from the update.
            frozen_encoder = jax.lax.stop_gradient(critic_in["params"]["encoder"])
            critic_in = networks.with_encoder(critic_in, {"params": {"encoder": frozen_encoder}})
        (critic_loss, (q, target, feature)), critic_grads = jax.value_and_grad(
            losses.critic_loss, has_aux=True
        )(
            critic_in,
            state.target_critic_params,
            state.actor_params,
            prior,
            alpha,
            batch,
            next_key,
        )
        if shared:  # the shared encoder is part of the actor's input: frozen with it
            encoder_grads = critic_grads["params"]["encoder"]
            zeros = jax.tree.map(jnp.zeros_like, encoder_grads)
            masked = keep_if_frozen(encoder_grads, zeros) if config.train_encoder else zeros
            critic_grads = networks.with_encoder(critic_grads, {"params": {"encoder": masked}})
        critic_params, critic_opt_state = _apply(
            critic_opt, critic_grads, state.critic_opt_state, state.critic_params
        )

        # 2. actor step against the updated critics; α is a constant here.
        (actor_loss, logp), actor_grads = jax.value_and_grad(losses.actor_loss, has_aux=True)(
            state.actor_params, prior, critic_params, alpha, batch.obs, actor_key, feature
        )
        actor_params, actor_opt_state = _apply(
            actor_opt, actor_grads, state.actor_opt_state, state.actor_params
        )
        if shared:
            actor_params = networks.with_encoder(actor_params, critic_params)

        # 3. temperature step in log space with log π detached.
        alpha_loss, alpha_grad = jax.value_and_grad(losses.alpha_loss)(state.log_alpha, logp)
        alpha_updates, alpha_opt_state = alpha_opt.update(alpha_grad, state.alpha_opt_state)
        log_alpha = optax.apply_updates(state.log_alpha, alpha_updates)

        # 4. Polyak target update, every update (also while the actor is frozen).
        new_state = SACState(
            actor_params=keep_if_frozen(actor_params, state.actor_params),
            critic_params=critic_params,
            target_critic_params=optax.incremental_update(
                target_of(critic_params), state.target_critic_params, config.tau
            ),
            log_alpha=keep_if_frozen(log_alpha, state.log_alpha),
            actor_opt_state=keep_if_frozen(actor_opt_state, state.actor_opt_state),
            critic_opt_state=critic_opt_state,
            alpha_opt_state=keep_if_frozen(alpha_opt_state, state.alpha_opt_state),
            prior_actor_params=prior,
            num_updates=state.num_updates + 1,
        )
        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "alpha_loss": alpha_loss,
            "alpha": alpha,
            "entropy": -jnp.mean(logp),
            "q_mean": jnp.mean(q),
            "target_q_mean": jnp.mean(target),
            "actor_frozen": frozen.astype(jnp.float32),
        }
        return new_state, metrics

    return SAC(
        config=config,
        obs_shape=obs_shape,
        obs_dtype=obs_dtype,
        action_size=int(action_size),
        init=init,
        init_from=init_from,
        act=act,
        update=update,
        actor_distribution=actor_distribution,
        q_values=q_values,
        policy_params=lambda state: state.actor_params,
        actor=actor,
        critic=critic,
        losses=losses,
    )
