"""Trajectory VAE of the latent-skill baselines (TaEc-RL, SPiRL): T ego-frame states ↔ z ∈ R^5.

The original ASAP-RL code runs both baselines over a pretrained ``VaeDecoder`` with a 5-dim
latent, embedding 64, hidden 64 and sequence length 10 (reference §9). Here:

- **Encoder** q(z | τ): an MLP (embedding 64 → hidden 64, ReLU) over the flattened
  (T, 4) trajectory → the mean and log std of a diagonal Gaussian over z. T is static and small
  (10), so a recurrent encoder buys nothing over an MLP of the whole window.
- **Decoder** p(τ | z, v_0): a GRU (hidden 64) that emits one ``[steer, accel]`` control in
  [-1, 1]² per step (through tanh), each integrated by the ego's kinematic bicycle
  (``envs.ego.bicycle_step``) from the start state (origin, heading 0, speed v_0). At step k
  its input is the embedding (Dense 64, ReLU) of [z, state_k] (closed loop: the state reached so
  far), its initial hidden state tanh(Dense(z, v_0)). Decoding through the bicycle rather than
  regressing states makes **every decoded trajectory kinematically feasible by construction**
  (speed in [0, v_max], curvature within the bicycle's steering limit, displacement per step at
  most v_max·dt, so ``follow_pose`` reproduces it exactly) whatever z the policy picks,
  including latents far from the training data. The data (bicycle rollouts, or demonstrations
  of an expert that drives the same bicycle) lie inside the decoder's range, so nothing is lost.
- **Conditioning on the start speed**: a skill must start from the ego's current speed to be
  executable, so v_0 is an input of the decoder, not something z has to encode; z describes
  the manoeuvre (turning, speeding up, braking) relative to where the ego already is. The
  encoder sees only the trajectory (its first speed pins v_0 to within a_max·dt anyway).
- **Normalisation** by fixed physical scales (``VAEConfig.position_scale_m``,
  ``heading_scale_rad``, ``max_speed``), never by data statistics, so the parameters are
  self-contained: ``VAEParams`` carries its ``VAEConfig`` as static metadata.

Loss (per trajectory, Kingma & Welling's ELBO with a β weight, in physical units):

    L = mean_k [ |p̂_k − p_k|² + w_ψ wrap(ψ̂_k − ψ_k)² + w_v (v̂_k − v_k)² ] + β KL(q(z|τ) ‖ N(0, I))

with positions in m (so the first term is in m²), ``heading_weight`` w_ψ in m²/rad² and
``speed_weight`` w_v in s² (m² per (m/s)²).

All functions are pure and take one example unless they say otherwise; batch with ``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from asap_jax.latent.data import TrajectoryData
from asap_jax.latent.data import take as take_data
from asap_jax.types import PyTree
from envs import validation
from envs.ego import bicycle_step
from envs.highway.config import HighwayConfig
from envs.highway.state import Ego

LATENT_DIM = 5  # the original's latent size
LOG_STD_MIN = -10.0
LOG_STD_MAX = 2.0
_CONTROL_INIT_SCALE = 1e-2  # small control head: the untrained decoder drives nearly straight


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """The VAE's architecture and the vehicle it decodes for (static, hashable).

    The kinematic fields default to ``envs.highway.config.HighwayConfig``'s ego; use
    ``VAEConfig.for_env(env.config)`` to take them from an environment.

    Attributes:
        horizon: T, states per trajectory (simulation steps per skill).
        latent_dim: size of z (the original: 5).
        embed_dim: width of the encoder's first layer and the decoder's input embedding.
        hidden_dim: width of the encoder's second layer and the decoder's GRU state.
        dt: simulation step in s.
        wheelbase_m: bicycle wheelbase in m.
        max_steer_rad: steering angle limit in rad.
        steer_gain_rad: steering angle per unit of the steer control in rad.
        accel_gain: acceleration per unit of the accel control in m/s².
        max_speed: speed limit in m/s.
    """

    horizon: int = 10
    latent_dim: int = LATENT_DIM
    embed_dim: int = 64
    hidden_dim: int = 64
    dt: float = 0.1
    wheelbase_m: float = 2.5
    max_steer_rad: float = 0.5
    steer_gain_rad: float = 0.4
    accel_gain: float = 4.0
    max_speed: float = 10.0

    def __post_init__(self):
        owner = "VAEConfig"
        count = functools.partial(validation.check_int, owner)
        num = functools.partial(validation.check_number, owner)
        count("horizon", self.horizon, lo=1, what="a number of simulation steps")
        for name in ("latent_dim", "embed_dim", "hidden_dim"):
            count(name, getattr(self, name), lo=1)
        num("dt", self.dt, lo=0.0, lo_open=True, unit="s")
        num("wheelbase_m", self.wheelbase_m, lo=0.0, lo_open=True, unit="m")
        num("max_steer_rad", self.max_steer_rad, lo=0.0, hi=1.5, lo_open=True, unit="rad")
        num("steer_gain_rad", self.steer_gain_rad, lo=0.0, hi=1.5, lo_open=True, unit="rad")
        num("accel_gain", self.accel_gain, lo=0.0, lo_open=True, unit="m/s²")
        num("max_speed", self.max_speed, lo=0.0, lo_open=True, unit="m/s")

    @classmethod
    def for_env(cls, env_config: Any, **overrides: Any) -> VAEConfig:
        """A config with the ego kinematics (and dt) of an environment's static config."""
        fields = dict(
            dt=env_config.dt,
            wheelbase_m=env_config.wheelbase_m,
            max_steer_rad=env_config.max_steer_rad,
            steer_gain_rad=env_config.steer_gain_rad,
            accel_gain=env_config.accel_gain,
            max_speed=env_config.ego_max_speed,
        )
        return cls(**{**fields, **overrides})

    def kinematics(self) -> HighwayConfig:
        """The bicycle's limits as the ``HighwayConfig`` that ``envs.ego.bicycle_step`` reads."""
        return HighwayConfig(
            dt=self.dt,
            wheelbase_m=self.wheelbase_m,
            max_steer_rad=self.max_steer_rad,
            steer_gain_rad=self.steer_gain_rad,
            accel_gain=self.accel_gain,
            ego_max_speed=self.max_speed,
        )

    @property
    def max_curvature(self) -> float:
        """The bicycle's largest path curvature tan(min(g_δ, δ_max)) / L in 1/m."""
        return math.tan(min(self.steer_gain_rad, self.max_steer_rad)) / self.wheelbase_m

    @property
    def position_scale_m(self) -> float:
        """Normalising scale of positions: the farthest reach v_max·dt·T in m."""
        return self.max_speed * self.dt * self.horizon

    @property
    def heading_scale_rad(self) -> float:
        """Normalising scale of headings: the largest turn κ_max·v_max·dt·T in rad."""
        return self.max_curvature * self.position_scale_m


@dataclasses.dataclass(frozen=True)
class VAETrainConfig:
    """Training settings of the trajectory VAE (static, hashable).

    Attributes:
        model: architecture and vehicle.
        beta: weight of the KL term (per trajectory, in m² per nat).
        heading_weight: w_ψ of the heading reconstruction term in m²/rad².
        speed_weight: w_v of the speed reconstruction term in s².
        learning_rate: Adam step size.
        batch_size: trajectories per update.
        num_steps: updates in total; a multiple of ``eval_every``.
        eval_every: updates between two held-out evaluations (one ``history`` row each).
        holdout_fraction: share of the data held out (never trained on).
    """

    model: VAEConfig = VAEConfig()
    beta: float = 1e-3
    heading_weight: float = 1.0
    speed_weight: float = 0.1
    learning_rate: float = 2e-3
    batch_size: int = 256
    num_steps: int = 3000
    eval_every: int = 100
    holdout_fraction: float = 0.1

    def __post_init__(self):
        owner = "VAETrainConfig"
        num = functools.partial(validation.check_number, owner)
        validation.check_type(owner, "model", self.model, VAEConfig)
        num("beta", self.beta, lo=0.0, unit="m² per nat")
        num("heading_weight", self.heading_weight, lo=0.0, unit="m²/rad²")
        num("speed_weight", self.speed_weight, lo=0.0, unit="s²")
        num("learning_rate", self.learning_rate, lo=0.0, lo_open=True)
        validation.check_int(owner, "batch_size", self.batch_size, lo=1)
        validation.check_int(owner, "eval_every", self.eval_every, lo=1)
        validation.check_int(
            owner,
            "num_steps",
            self.num_steps,
            lo=self.eval_every,
            what=f"an integer multiple of eval_every ({self.eval_every})",
        )
        if self.num_steps % self.eval_every:
            raise ValueError(
                f"{owner}.num_steps must be an integer multiple of eval_every "
                f"({self.eval_every}), got {self.num_steps}."
            )
        num("holdout_fraction", self.holdout_fraction, lo=0.0, hi=1.0, lo_open=True, hi_open=True)

    @property
    def num_evals(self) -> int:
        """Rows of the training history (held-out evaluations)."""
        return self.num_steps // self.eval_every


@struct.dataclass
class VAEParams:
    """The VAE's parameters with their static config (a pytree; the config is metadata).

    Attributes:
        config: the architecture and vehicle the weights belong to (not a leaf).
        encoder: flax variables of the encoder.
        decoder: flax variables of the decoder (all that ``decode`` and the skill env need).
    """

    config: VAEConfig = struct.field(pytree_node=False)
    encoder: PyTree
    decoder: PyTree


def _normalise(config: VAEConfig, states: jax.Array) -> jax.Array:
    """(..., 4) physical [x, y, heading, speed] → (..., 4) of order one (fixed scales)."""
    scale = jnp.asarray(
        [
            config.position_scale_m,
            config.position_scale_m,
            config.heading_scale_rad,
            config.max_speed,
        ],
        jnp.float32,
    )
    return states / scale


class Encoder(nn.Module):
    """q(z | τ): (T, 4) ego-frame trajectory → (mu, log_std), each (latent_dim,)."""

    config: VAEConfig

    @nn.compact
    def __call__(self, traj: jax.Array) -> tuple[jax.Array, jax.Array]:
        cfg = self.config
        x = _normalise(cfg, traj).reshape(-1)
        x = nn.relu(nn.Dense(cfg.embed_dim)(x))
        x = nn.relu(nn.Dense(cfg.hidden_dim)(x))
        mu = nn.Dense(cfg.latent_dim)(x)
        log_std = nn.Dense(cfg.latent_dim)(x)
        return mu, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class Decoder(nn.Module):
    """p(τ | z, v_0) as two pure pieces (the rollout itself is ``decode``'s ``lax.scan``).

    ``initial(z, v0)``: (latent_dim,), () m/s → the GRU's first hidden state (hidden_dim,).
    ``step(hidden, z, state)``: the state reached so far, (4,) ego-frame [x, y, heading,
    speed] in SI units → the next hidden state and the ``[steer, accel]`` control in [-1, 1]².
    ``__call__`` runs both once, to create the parameters.
    """

    config: VAEConfig

    def setup(self):
        cfg = self.config
        self.init_hidden = nn.Dense(cfg.hidden_dim)
        self.embed = nn.Dense(cfg.embed_dim)
        self.gru = nn.GRUCell(cfg.hidden_dim)
        self.control = nn.Dense(2, kernel_init=nn.initializers.normal(_CONTROL_INIT_SCALE))

    def initial(self, z: jax.Array, start_speed: jax.Array) -> jax.Array:
        return jnp.tanh(self.init_hidden(jnp.append(z, start_speed / self.config.max_speed)))

    def step(
        self, hidden: jax.Array, z: jax.Array, state: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        x = nn.relu(self.embed(jnp.concatenate([z, _normalise(self.config, state)])))
        hidden, _ = self.gru(hidden, x)
        return hidden, jnp.tanh(self.control(hidden))

    def __call__(self, z: jax.Array, start_speed: jax.Array) -> tuple[jax.Array, jax.Array]:
        hidden = self.initial(z, start_speed)
        return self.step(hidden, z, jnp.zeros((4,), jnp.float32))


def init_vae(config: VAEConfig, key: jax.Array) -> VAEParams:
    """Fresh encoder and decoder parameters."""
    validation.check_type("init_vae", "config", config, VAEConfig)
    enc_key, dec_key = jax.random.split(key)
    traj = jnp.zeros((config.horizon, 4), jnp.float32)
    z = jnp.zeros((config.latent_dim,), jnp.float32)
    return VAEParams(
        config=config,
        encoder=Encoder(config).init(enc_key, traj),
        decoder=Decoder(config).init(dec_key, z, jnp.zeros((), jnp.float32)),
    )


def _check_traj(owner: str, config: VAEConfig, traj: jax.Array, batched: bool) -> None:
    want = ("B", config.horizon, 4) if batched else (config.horizon, 4)
    if traj.ndim != len(want) or tuple(traj.shape[-2:]) != (config.horizon, 4):
        raise ValueError(
            f"{owner}: trajectories must have shape {want} [x, y, heading, speed] for this VAE "
            f"(horizon {config.horizon}), got {traj.shape}."
            + ("" if batched else " Batch with jax.vmap.")
        )


def encode(params: VAEParams, traj: jax.Array) -> tuple[jax.Array, jax.Array]:
    """q(z | τ) of one trajectory.

    Args:
        params: the VAE.
        traj: (T, 4) ego-frame [x (m), y (m), heading (rad), speed (m/s)] after steps 1..T.

    Returns:
        ``(mu, log_std)``, each (latent_dim,).
    """
    traj = jnp.asarray(traj, jnp.float32)
    _check_traj("encode", params.config, traj, batched=False)
    return Encoder(params.config).apply(params.encoder, traj)


def decode(params: VAEParams, z: jax.Array, start_speed: jax.Array) -> jax.Array:
    """The skill z stands for, from a start state at the origin with heading 0.

    Args:
        params: the VAE (only ``params.decoder`` is used).
        z: (latent_dim,) latent.
        start_speed: () speed of the start state in m/s (clipped to [0, v_max]).

    Returns:
        (T, 4) ego-frame [x (m), y (m), heading (rad), speed (m/s)] after steps 1..T; a
        kinematic-bicycle rollout, so always feasible.
    """
    z = jnp.asarray(z, jnp.float32)
    if z.shape != (params.config.latent_dim,):
        raise ValueError(
            f"decode: z must have shape ({params.config.latent_dim},), got {z.shape}. "
            "Batch with jax.vmap."
        )
    config = params.config
    vehicle = config.kinematics()
    module = Decoder(config)
    v0 = jnp.clip(jnp.asarray(start_speed, jnp.float32), 0.0, config.max_speed)
    hidden = module.apply(params.decoder, z, v0, method=Decoder.initial)
    zero = jnp.zeros((), jnp.float32)
    start = Ego(x=zero, y=zero, heading=zero, speed=v0, accel=zero, steer=zero)

    def body(carry, _):
        hidden, ego = carry
        state = jnp.stack([ego.x, ego.y, ego.heading, ego.speed])
        hidden, control = module.apply(params.decoder, hidden, z, state, method=Decoder.step)
        ego = bicycle_step(vehicle, ego, control)
        return (hidden, ego), jnp.stack([ego.x, ego.y, ego.heading, ego.speed])

    _, traj = jax.lax.scan(body, (hidden, start), None, length=config.horizon)
    return traj


def _wrap(angle: jax.Array) -> jax.Array:
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def reconstruction_terms(
    config: VAETrainConfig, recon: jax.Array, traj: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Weighted squared error (m²) and mean position error (m) of one reconstruction.

    Args:
        config: loss weights.
        recon, traj: (T, 4) reconstructed and true states.

    Returns:
        ``(squared_error_m2, position_error_m)``, each ().
    """
    d_pos2 = jnp.sum((recon[:, :2] - traj[:, :2]) ** 2, axis=-1)
    d_head = _wrap(recon[:, 2] - traj[:, 2])
    d_speed = recon[:, 3] - traj[:, 3]
    squared = d_pos2 + config.heading_weight * d_head**2 + config.speed_weight * d_speed**2
    return jnp.mean(squared), jnp.mean(jnp.sqrt(d_pos2 + 1e-12))


def kl_to_standard_normal(mu: jax.Array, log_std: jax.Array) -> jax.Array:
    """KL(N(mu, σ²) ‖ N(0, I)) in nats, summed over the last axis; (..., Z) → (...)."""
    return jnp.sum(0.5 * (mu**2 + jnp.exp(2.0 * log_std)) - log_std - 0.5, axis=-1)


def vae_loss(
    config: VAETrainConfig,
    params: VAEParams,
    traj: jax.Array,
    start_speed: jax.Array,
    key: jax.Array,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The β-VAE loss of a batch (see the module docstring), one reparameterised sample each.

    Args:
        config: loss weights.
        params: the VAE.
        traj: (B, T, 4) ego-frame trajectories.
        start_speed: (B,) start speeds in m/s.
        key: PRNG key of the latent samples.

    Returns:
        ``(loss, metrics)``: the batch mean of L (m²) and ``reconstruction_m2``, ``kl`` (nats),
        ``position_error_m`` (m, of the sampled z), each a batch mean.
    """
    traj = jnp.asarray(traj, jnp.float32)
    _check_traj("vae_loss", params.config, traj, batched=True)
    keys = jax.random.split(key, traj.shape[0])

    def one(tr, v0, k):
        mu, log_std = encode(params, tr)
        z = mu + jnp.exp(log_std) * jax.random.normal(k, mu.shape)
        squared, pos_err = reconstruction_terms(config, decode(params, z, v0), tr)
        return squared, kl_to_standard_normal(mu, log_std), pos_err

    squared, kl, pos_err = jax.vmap(one)(traj, jnp.asarray(start_speed, jnp.float32), keys)
    loss = jnp.mean(squared + config.beta * kl)
    metrics = {
        "reconstruction_m2": jnp.mean(squared),
        "kl": jnp.mean(kl),
        "position_error_m": jnp.mean(pos_err),
    }
    return loss, metrics


def reconstruct(params: VAEParams, traj: jax.Array, start_speed: jax.Array) -> jax.Array:
    """decode(encoder mean) of one trajectory: (T, 4), () → (T, 4)."""
    mu, _ = encode(params, traj)
    return decode(params, mu, start_speed)


def reconstruction_error_m(params: VAEParams, data: TrajectoryData) -> jax.Array:
    """Mean position error in m of reconstructing ``data`` from the encoder means.

    Args:
        params: the VAE.
        data: traj (N, T, 4) and start_speed (N,).

    Returns:
        () mean over trajectories and steps of |p̂_k − p_k| in m.
    """
    traj = jnp.asarray(data.traj, jnp.float32)
    _check_traj("reconstruction_error_m", params.config, traj, batched=True)
    recon = jax.vmap(reconstruct, in_axes=(None, 0, 0))(
        params, traj, jnp.asarray(data.start_speed, jnp.float32)
    )
    return jnp.mean(jnp.linalg.norm(recon[..., :2] - traj[..., :2], axis=-1))


def holdout_size(num: int, fraction: float) -> int:
    """Held-out trajectories of a dataset of ``num``: at least 1, at most num − 1."""
    return min(max(1, round(num * fraction)), num - 1)


@functools.partial(jax.jit, static_argnums=0)
def train_vae(
    config: VAETrainConfig, data: TrajectoryData, key: jax.Array
) -> tuple[VAEParams, dict[str, jax.Array]]:
    """Train the VAE with Adam on minibatches of a random split of ``data``; jitted.

    A random ``holdout_fraction`` of the trajectories is held out (never trained on); every
    ``eval_every`` updates the held-out ``reconstruction_error_m`` is recorded.

    Args:
        config: settings (static).
        data: traj (N, T, 4), start_speed (N,), N ≥ 2.
        key: PRNG key (initialisation, split, minibatches, latent samples).

    Returns:
        ``(params, history)``: the final parameters and a dict of (num_evals,) arrays:
        ``step``, ``train/loss``, ``train/reconstruction_m2``, ``train/kl``,
        ``train/position_error_m`` (means over the updates of that row) and
        ``eval/reconstruction_error_m`` (held out, after that row's updates).

    Raises:
        ValueError: (at trace time) trajectories of another horizon or fewer than 2.
    """
    traj = jnp.asarray(data.traj, jnp.float32)
    _check_traj("train_vae", config.model, traj, batched=True)
    num = traj.shape[0]
    if num < 2 or data.start_speed.shape != (num,):
        raise ValueError(
            f"train_vae needs at least 2 trajectories and one start speed each, got traj "
            f"{traj.shape} and start_speed {data.start_speed.shape}."
        )
    data = TrajectoryData(traj, jnp.asarray(data.start_speed, jnp.float32))
    init_key, split_key, run_key = jax.random.split(key, 3)
    perm = jax.random.permutation(split_key, num)
    num_val = holdout_size(num, config.holdout_fraction)
    val, train = take_data(data, perm[:num_val]), take_data(data, perm[num_val:])
    params = init_vae(config.model, init_key)
    optimiser = optax.adam(config.learning_rate)

    def update(carry, k):
        params, opt_state = carry
        batch_key, loss_key = jax.random.split(k)
        idx = jax.random.randint(batch_key, (config.batch_size,), 0, num - num_val)
        (loss, metrics), grads = jax.value_and_grad(vae_loss, argnums=1, has_aux=True)(
            config, params, train.traj[idx], train.start_speed[idx], loss_key
        )
        updates, opt_state = optimiser.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), dict(metrics, loss=loss)

    def chunk(carry, k):
        carry, metrics = jax.lax.scan(update, carry, jax.random.split(k, config.eval_every))
        row = {f"train/{name}": jnp.mean(v) for name, v in metrics.items()}
        row["eval/reconstruction_error_m"] = reconstruction_error_m(carry[0], val)
        return carry, row

    (params, _), history = jax.lax.scan(
        chunk, (params, optimiser.init(params)), jax.random.split(run_key, config.num_evals)
    )
    history["step"] = (jnp.arange(config.num_evals) + 1) * config.eval_every
    return params, history
