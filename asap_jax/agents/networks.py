"""Actor, critic and value networks (flax linen) for SAC and PPO.

Three architectures, selected by name:

- `"paper"`: the released ASAP-RL `ConvQAC` (reference §7.1). Conv 128-128-64, 3×3, stride 2,
  VALID padding (200 → 99 → 49 → 24), flatten, Dense 64. The actor's encoder has no activation
  between its convs (a linear conv stack, as released); the critics' encoders use ReLU. Nothing
  is shared: the actor and each critic own an encoder. Actor: ReLU → Dense 64 + ReLU → mu and
  log_sigma Dense(A). Critic: concat(feature, action) → Dense(64 + A) + ReLU → Dense 1. At
  200×200×5 and A = 3 this is 7,773,670 parameters, 91% of them in the flatten → Dense 64 layers.
- `"light"`: the CPU default for images. The same layout with conv widths 16-32-32 and ReLU in
  every encoder (the actor's linear conv stack is a quirk of the release, not kept here). At
  64×64×5 it has 0.36 M parameters in total (actor and both critics); at 200×200×5 3.6 M.
- `"mlp"`: vector observations. Actor: MLP(hidden_sizes, ReLU) → mu, log_sigma. Critic:
  MLP(hidden_sizes, ReLU) over concat(obs, action) → 1, the usual SAC MLP layout.

Observations carry one batch dimension in front: `(B, *observation_shape)`. uint8 inputs are scaled
to [0, 1] inside the networks so replay can keep images as uint8. The mu and log_sigma layers are
initialised from U(−3e−3, 3e−3) (weights and biases, as the release); everything else uses flax
defaults (LeCun normal weights, zero biases) rather than PyTorch's defaults.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

ARCHITECTURES = ("mlp", "light", "paper")
LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0
HEAD_INIT_SCALE = 3e-3

_CONV_CHANNELS = {"paper": (128, 128, 64), "light": (16, 32, 32)}
_FEATURE_DIM = 64


def _head_init(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
    """U(−3e−3, 3e−3), the release's `init_w` for the Gaussian head (kernel and bias)."""
    return jax.random.uniform(key, shape, dtype, -HEAD_INIT_SCALE, HEAD_INIT_SCALE)


def _to_float(obs: jax.Array) -> jax.Array:
    if obs.dtype == jnp.uint8:
        return obs.astype(jnp.float32) / 255.0
    return obs.astype(jnp.float32)


def _flatten(obs: jax.Array) -> jax.Array:
    """(B, *obs_shape) → (B, prod(obs_shape)) float32; MLPs take exactly one batch axis."""
    return _to_float(obs).reshape((obs.shape[0], -1))


def validate_architecture(architecture: str, observation_shape: tuple[int, ...]) -> None:
    """Raises ValueError when `architecture` cannot take observations of `observation_shape`."""
    if architecture not in ARCHITECTURES:
        raise ValueError(f"architecture={architecture!r} is unknown; choose one of {ARCHITECTURES}")
    if architecture != "mlp":
        if len(observation_shape) != 3:
            raise ValueError(
                f"architecture={architecture!r} needs image observations (H, W, C), got shape "
                f"{observation_shape}; use architecture='mlp' for vector observations"
            )
        h, w = observation_shape[:2]
        if min(h, w) < 15:
            raise ValueError(
                f"architecture={architecture!r} needs images of at least 15×15 (three VALID "
                f"stride-2 3×3 convs), got {observation_shape}"
            )


class ConvEncoder(nn.Module):
    """Stride-2 VALID 3×3 convs, flatten, Dense(feature_dim); no activation after the Dense.

    Attributes:
        channels: output channels of each conv.
        conv_activation: ReLU after each conv (False gives the release's linear actor encoder).
        feature_dim: width of the output feature.
    """

    channels: Sequence[int]
    conv_activation: bool = True
    feature_dim: int = _FEATURE_DIM

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        """(B, H, W, C) uint8 or float → (B, feature_dim) float32."""
        x = _to_float(obs)
        for c in self.channels:
            x = nn.Conv(c, kernel_size=(3, 3), strides=(2, 2), padding="VALID")(x)
            if self.conv_activation:
                x = nn.relu(x)
        x = x.reshape((*x.shape[:-3], -1))
        return nn.Dense(self.feature_dim)(x)


class MLP(nn.Module):
    """Dense layers with ReLU after each of `hidden_sizes`, optional linear output layer."""

    hidden_sizes: Sequence[int]
    output_size: int | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for h in self.hidden_sizes:
            x = nn.relu(nn.Dense(h)(x))
        if self.output_size is not None:
            x = nn.Dense(self.output_size)(x)
        return x


class Actor(nn.Module):
    """Gaussian policy head over pre-tanh actions: obs → (mu, log_std), each (B, action_size).

    log_std is clamped to [LOG_STD_MIN, LOG_STD_MAX] = [−20, 2] as in the release.
    """

    action_size: int
    architecture: str = "mlp"
    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.architecture == "mlp":
            x = _flatten(obs)
            x = MLP(self.hidden_sizes)(x)
        else:
            x = ConvEncoder(
                _CONV_CHANNELS[self.architecture],
                conv_activation=self.architecture != "paper",
            )(obs)
            x = nn.relu(x)
            x = nn.relu(nn.Dense(_FEATURE_DIM)(x))
        mu = nn.Dense(self.action_size, kernel_init=_head_init, bias_init=_head_init)(x)
        log_std = nn.Dense(self.action_size, kernel_init=_head_init, bias_init=_head_init)(x)
        return mu, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class Critic(nn.Module):
    """One Q network: (obs (B, ...), action (B, A)) → Q (B,)."""

    architecture: str = "mlp"
    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        if self.architecture == "mlp":
            x = _flatten(obs)
            x = jnp.concatenate([x, action], axis=-1)
            return MLP(self.hidden_sizes, output_size=1)(x)[..., 0]
        feature = ConvEncoder(_CONV_CHANNELS[self.architecture], conv_activation=True)(obs)
        x = jnp.concatenate([feature, action], axis=-1)
        x = nn.relu(nn.Dense(x.shape[-1])(x))
        return nn.Dense(1)(x)[..., 0]


class TwinCritic(nn.Module):
    """Two independent critics (own encoders), params stacked on a leading axis of size 2.

    Returns Q of shape (2, B).
    """

    architecture: str = "mlp"
    hidden_sizes: Sequence[int] = (256, 256)
    num_critics: int = 2

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        return ensemble(self.architecture, self.hidden_sizes)(obs, action)


class ValueNetwork(nn.Module):
    """State-value network for PPO: obs (B, ...) → V (B,)."""

    architecture: str = "mlp"
    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        if self.architecture == "mlp":
            x = _flatten(obs)
            return MLP(self.hidden_sizes, output_size=1)(x)[..., 0]
        x = ConvEncoder(_CONV_CHANNELS[self.architecture], conv_activation=True)(obs)
        x = nn.relu(nn.Dense(_FEATURE_DIM)(nn.relu(x)))
        return nn.Dense(1)(x)[..., 0]


def count_params(params) -> int:
    """Total number of scalar parameters in a pytree."""
    return int(sum(x.size for x in jax.tree.leaves(params)))
