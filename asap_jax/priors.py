"""Expert priors: supervised actor pretraining on recovered skills (paper Eq. 2).

The actor π(θ|s) is the SAC actor (a tanh-Gaussian). Pretraining maximises
``E_{(s,θ)~D_θ}[log π(θ|s) + β H(π(·|s))]`` with Adam over minibatches; every epoch is one jitted
``lax.scan``. H is the entropy of the pre-tanh Gaussian, Σ_d (log σ_d + ½ log 2πe) (the tanh
entropy has no closed form; the two differ by the expected log-Jacobian). The parameters with
the lowest held-out negative log-likelihood are kept, as the original keeps its best checkpoint.

``loss="reference"`` reproduces the released code's variant (reference §7.4): the target is the
pre-tanh value arctanh(θ), the "NLL" is −log Σ_d N(y_d; μ_d, σ_d) (densities summed over
dimensions) and a KL(N(μ, σ) ‖ N(μ, 0.61)) term with weight 1 pulls σ towards 0.61.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax

from asap_jax.agents.distribution import log_prob
from asap_jax.agents.sac import SAC
from envs import validation

_HALF_LOG_2PIE = 0.5 * math.log(2.0 * math.pi * math.e)
PRETRAIN_NON_FINITE_HINT = (
    "Likely causes: a learning rate too large, NaN or infinite observations or recovered "
    "actions, or NaN initial parameters. Pretraining stopped; nothing of it was kept."
)


@dataclasses.dataclass(frozen=True)
class ActorPretrainConfig:
    """Actor pretraining settings.

    Attributes:
        epochs: passes over the training split.
        batch_size: minibatch size.
        learning_rate: Adam step size (the original: 1e-3).
        decay_every_epochs: the learning rate halves every this many epochs (the original: 100).
        entropy_weight: β of Eq. 2.
        holdout_fraction: share of the data held out for the validation NLL (disjoint).
        action_margin: recovered actions are clipped to ±(1 − margin) before arctanh.
        loss: ``"paper"`` (Eq. 2) or ``"reference"`` (the released variant).
        reference_sigma: σ target of the reference variant's KL term.
        reference_kl_weight: weight of that term.
    """

    epochs: int = 50
    batch_size: int = 128
    learning_rate: float = 1e-3
    decay_every_epochs: int = 100
    entropy_weight: float = 1e-3
    holdout_fraction: float = 0.1
    action_margin: float = 1e-3
    loss: Literal["paper", "reference"] = "paper"
    reference_sigma: float = 0.61
    reference_kl_weight: float = 1.0

    def __post_init__(self):
        owner = "ActorPretrainConfig"
        num = functools.partial(validation.check_number, owner)
        for name in ("epochs", "batch_size", "decay_every_epochs"):
            validation.check_int(owner, name, getattr(self, name), lo=1)
        num("learning_rate", self.learning_rate, lo=0.0, lo_open=True)
        num("entropy_weight", self.entropy_weight, lo=0.0)
        num("holdout_fraction", self.holdout_fraction, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
        num("action_margin", self.action_margin, lo=0.0, hi=0.5, lo_open=True, hi_open=True)
        validation.check_choice(owner, "loss", self.loss, ("paper", "reference"))
        num("reference_sigma", self.reference_sigma, lo=0.0, lo_open=True)
        num("reference_kl_weight", self.reference_kl_weight, lo=0.0)


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
    """Refinement of the pretrained actor by DAgger (Ross et al., 2011) with the rule expert.

    Behaviour cloning learns from the states the expert visits; in closed loop the actor soon
    drifts into states the expert never showed it (driving too fast into a slower leader, at
    the wrong speed into a junction) and crashes. Each round rolls out the current actor,
    labels every state it visits with the skill the rule expert drives from there
    (``asap_jax.demos.make_relabeller``, recovered like the demonstrations), adds them to the
    data and fits the actor again on all of it.

    Attributes:
        rounds: DAgger rounds after the first fit (0: behaviour cloning only, the paper's).
        episodes: actor episodes rolled out per round (vmapped).
        max_decisions: skill budget per episode; None: the pipeline's evaluation budget.
        label_noise_std: perturbation of the labelling expert's actions (0: its own skill).
    """

    rounds: int = 0
    episodes: int = 256
    max_decisions: int | None = None
    label_noise_std: float = 0.0

    def __post_init__(self):
        owner = "DaggerConfig"
        validation.check_int(owner, "rounds", self.rounds, lo=0)
        validation.check_int(owner, "episodes", self.episodes, lo=1)
        if self.max_decisions is not None:
            validation.check_int(owner, "max_decisions", self.max_decisions, lo=1)
        validation.check_number(owner, "label_noise_std", self.label_noise_std, lo=0.0)


def pretrain_loss(
    config: ActorPretrainConfig, mu: jax.Array, log_std: jax.Array, action: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Pretraining loss of a batch and its metrics.

    Args:
        config: settings (loss variant, β).
        mu, log_std: (B, A) the actor's pre-tanh Gaussian.
        action: (B, A) recovered actions in [-1, 1].

    Returns:
        ``(loss, {"nll": ..., "entropy": ...})``; ``nll`` is always the paper's tanh-Gaussian
        negative log-likelihood, so the two variants are compared on one scale.
    """
    a = jnp.clip(action, -1.0 + config.action_margin, 1.0 - config.action_margin)
    nll = -jnp.mean(log_prob(mu, log_std, a))
    entropy = jnp.mean(jnp.sum(log_std + _HALF_LOG_2PIE, axis=-1))
    if config.loss == "paper":
        loss = nll - config.entropy_weight * entropy
    else:
        y = jnp.arctanh(a)
        z = (y - mu) * jnp.exp(-log_std)
        density = jnp.exp(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi))
        summed = -jnp.mean(jnp.log(jnp.maximum(jnp.sum(density, axis=-1), 1e-20)))
        sigma = jnp.exp(log_std)
        s0 = config.reference_sigma
        kl = jnp.mean(jnp.sum(jnp.log(s0 / sigma) + sigma**2 / (2 * s0**2) - 0.5, axis=-1))
        loss = summed + config.reference_kl_weight * kl
    return loss, {"nll": nll, "entropy": entropy}


def split_holdout(num: int, fraction: float, key: jax.Array) -> tuple[np.ndarray, np.ndarray]:
    """Disjoint random (train, validation) index arrays; validation has ≥ 1 item when num ≥ 2."""
    perm = np.asarray(jax.random.permutation(key, num))
    num_val = min(max(1, round(num * fraction)), num - 1) if num >= 2 else 0
    return np.sort(perm[num_val:]), np.sort(perm[:num_val])


def pretrain_actor(
    sac: SAC,
    actor_params: Any,
    inputs: Any,
    actions: np.ndarray,
    key: jax.Array,
    config: ActorPretrainConfig,
    *,
    obs_fn: Callable[[Any], jax.Array] | None = None,
    progress: Callable[[int, dict[str, float]], None] | None = None,
) -> tuple[Any, list[dict[str, float]]]:
    """Pretrain the SAC actor on (observation, recovered action) pairs.

    Args:
        sac: the agent whose actor is trained (``make_sac(...)``).
        actor_params: initial actor parameters.
        inputs: a pytree of arrays with leading axis N: the observations, or whatever
            ``obs_fn`` turns into observations (e.g. scene states rendered to BEV per batch, so
            that the dataset stays small).
        actions: (N, A) recovered actions in [-1, 1].
        key: PRNG key (split, shuffling).
        config: settings.
        obs_fn: maps a batch of ``inputs`` to a batch of observations; identity if None.
        progress: called after every epoch with (epoch, metrics).

    Returns:
        ``(best_actor_params, history)`` where history holds one dict per epoch with
        ``train_loss``, ``train_nll``, ``val_nll`` and ``entropy``.

    Raises:
        NonFiniteLossError: a loss or metric of an epoch (or the initial validation NLL) is
            NaN or infinite; training stops instead of going on with a broken actor.
    """
    obs_fn = (lambda x: x) if obs_fn is None else obs_fn
    actions = jnp.asarray(actions, jnp.float32)
    num = actions.shape[0]
    if num < 2:
        raise ValueError(f"actor pretraining needs at least 2 examples, got {num}.")
    if actions.ndim != 2 or actions.shape[1] != sac.action_size:
        raise ValueError(
            f"actions must be (N, {sac.action_size}) for this agent, got {actions.shape}."
        )
    split_key, key = jax.random.split(key)
    train_idx, val_idx = split_holdout(num, config.holdout_fraction, split_key)
    take = lambda tree, idx: jax.tree_util.tree_map(lambda x: jnp.asarray(x)[idx], tree)
    train_in, train_act = take(inputs, train_idx), actions[train_idx]
    val_in, val_act = take(inputs, val_idx), actions[val_idx]
    batch = min(config.batch_size, len(train_idx))
    steps_per_epoch = max(1, len(train_idx) // batch)
    schedule = optax.exponential_decay(
        config.learning_rate, config.decay_every_epochs * steps_per_epoch, 0.5, staircase=True
    )
    opt = optax.adam(schedule)

    def loss_fn(params, inp, act):
        mu, log_std = sac.actor_distribution(params, obs_fn(inp))
        return pretrain_loss(config, mu, log_std, act)

    @jax.jit
    def epoch(params, opt_state, key):
        perm = jax.random.permutation(key, len(train_idx))[: steps_per_epoch * batch]
        perm = perm.reshape(steps_per_epoch, batch)

        def body(carry, idx):
            params, opt_state = carry
            (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                params, take(train_in, idx), train_act[idx]
            )
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), (loss, aux)

        (params, opt_state), (loss, aux) = jax.lax.scan(body, (params, opt_state), perm)
        return params, opt_state, loss.mean(), jax.tree_util.tree_map(jnp.mean, aux)

    @jax.jit
    def validate(params):
        chunk = min(1024, len(val_idx))
        num_chunks = -(-len(val_idx) // chunk)
        idx = jnp.arange(num_chunks * chunk) % len(val_idx)
        weights = (jnp.arange(num_chunks * chunk) < len(val_idx)).astype(jnp.float32)

        def body(total, i):
            sl = jax.lax.dynamic_slice_in_dim(idx, i * chunk, chunk)
            w = jax.lax.dynamic_slice_in_dim(weights, i * chunk, chunk)
            mu, log_std = sac.actor_distribution(params, obs_fn(take(val_in, sl)))
            a = jnp.clip(val_act[sl], -1.0 + config.action_margin, 1.0 - config.action_margin)
            return total + jnp.sum(w * -log_prob(mu, log_std, a)), None

        total, _ = jax.lax.scan(body, jnp.zeros(()), jnp.arange(num_chunks))
        return total / len(val_idx)

    params, opt_state = actor_params, opt.init(actor_params)
    best_params, best_val = params, float(validate(params))
    validation.check_finite_metrics(
        {"val_nll": best_val},
        where="actor pretraining before the first epoch",
        hint="The initial actor or the held-out data (observations, recovered actions) hold "
        "NaN or infinite values.",
    )
    history = [
        {
            "epoch": 0,
            "train_loss": float("nan"),
            "train_nll": float("nan"),
            "val_nll": best_val,
            "entropy": float("nan"),
        }
    ]
    for e in range(1, config.epochs + 1):
        key, ek = jax.random.split(key)
        params, opt_state, loss, aux = epoch(params, opt_state, ek)
        val = float(validate(params))
        record = {
            "epoch": e,
            "train_loss": float(loss),
            "train_nll": float(aux["nll"]),
            "val_nll": val,
            "entropy": float(aux["entropy"]),
        }
        validation.check_finite_metrics(
            {k: v for k, v in record.items() if k != "epoch"},
            where=f"actor pretraining epoch {e}",
            hint=PRETRAIN_NON_FINITE_HINT,
        )
        history.append(record)
        if val < best_val:
            best_params, best_val = params, val
        if progress is not None:
            progress(e, record)
    return best_params, history
