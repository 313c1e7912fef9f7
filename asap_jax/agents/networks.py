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
- `"patch"`: the fast image architecture (DrQ-v2's layout, Yarats et al. 2021). One encoder is
  shared by the actor and both critics and learns from the critics' gradient only; the actor
  reads its output through a stop-gradient. The encoder has no 3×3 convolution: a 4×4
  space-to-depth patch embedding (each 4×4×C patch → Dense 32, a matrix product) and two 2×2
  stride-2 stages (2×2 patches → Dense 64), then flatten → Dense 64 → LayerNorm → tanh. Every
  pixel reaches the feature, as in the convolutions it replaces; images whose side is not a
  multiple of 16 are zero-padded evenly on both sides. Heads as in `"paper"`: actor Dense 64 +
  ReLU → mu, log_sigma; each critic concat(feature, action) → Dense(64 + A) + ReLU → Dense 1.
  At 64×64×5: 93 k parameters in the encoder, 0.2 M in the actor (with its copy of the
  encoder) and the critics together.
- `"mlp"`: vector observations. Actor: MLP(hidden_sizes, ReLU) → mu, log_sigma. Critic:
  MLP(hidden_sizes, ReLU) over concat(obs, action) → 1, the usual SAC MLP layout.

With `"patch"` the actor's parameters hold a copy of the shared encoder (the critics' encoder,
copied after every SAC update), so an actor's parameters alone still map observations to
actions; the target critics hold only their heads (they read the online encoder's features).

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

from asap_jax.types import PyTree

ARCHITECTURES = ("mlp", "light", "paper", "patch")
SHARED_ENCODER_ARCHITECTURES = ("patch",)
LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0
HEAD_INIT_SCALE = 3e-3

_CONV_CHANNELS = {"paper": (128, 128, 64), "light": (16, 32, 32)}
_FEATURE_DIM = 64
PATCH_SIZE = 4
PATCH_CHANNELS = (32, 64, 64)
PATCH_STRIDE = PATCH_SIZE * 2 ** (len(PATCH_CHANNELS) - 1)  # 16 px per output cell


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
        if architecture in SHARED_ENCODER_ARCHITECTURES:
            if min(h, w) < PATCH_STRIDE:
                raise ValueError(
                    f"architecture={architecture!r} needs images of at least {PATCH_STRIDE}×"
                    f"{PATCH_STRIDE} (one cell of its stride-{PATCH_STRIDE} encoder), got "
                    f"{observation_shape}"
                )
            return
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


def shares_encoder(architecture: str) -> bool:
    """True when the actor and critics of `architecture` share one encoder (see module doc)."""
    return architecture in SHARED_ENCODER_ARCHITECTURES


def space_to_depth(x: jax.Array, block: int) -> jax.Array:
    """(B, H, W, C) → (B, H/block, W/block, block·block·C): each block×block patch as a vector."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // block, block, w // block, block, c)
    return x.transpose(0, 1, 3, 2, 4, 5).reshape(b, h // block, w // block, block * block * c)


def patch_grid(height: int, width: int) -> tuple[int, int]:
    """Cells of `PatchEncoder`'s last stage for an image of height × width pixels."""
    return -(-height // PATCH_STRIDE), -(-width // PATCH_STRIDE)


class PatchEncoder(nn.Module):
    """Space-to-depth patch encoder: every layer is a matrix product (see module doc).

    Attributes:
        channels: output width of the 4×4 patch embedding and of each 2×2 stage.
        feature_dim: width of the output feature.
    """

    channels: Sequence[int] = PATCH_CHANNELS
    feature_dim: int = _FEATURE_DIM

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        """(B, H, W, C) uint8 or float → (B, feature_dim) float32 in (−1, 1)."""
        x = _to_float(obs)
        stride = PATCH_SIZE * 2 ** (len(self.channels) - 1)
        h, w = x.shape[-3:-1]
        pad_h, pad_w = -h % stride, -w % stride
        if pad_h or pad_w:
            pads = ((0, 0), (pad_h // 2, pad_h - pad_h // 2), (pad_w // 2, pad_w - pad_w // 2))
            x = jnp.pad(x, (*pads, (0, 0)))
        for i, c in enumerate(self.channels):
            x = nn.relu(nn.Dense(c)(space_to_depth(x, PATCH_SIZE if i == 0 else 2)))
        x = x.reshape((x.shape[0], -1))
        return jnp.tanh(nn.LayerNorm()(nn.Dense(self.feature_dim)(x)))


def _check_feature(architecture: str, feature: jax.Array | None) -> None:
    if feature is not None and not shares_encoder(architecture):
        raise ValueError(
            f"a precomputed feature is only taken by the shared-encoder architectures "
            f"{SHARED_ENCODER_ARCHITECTURES}, not {architecture!r}"
        )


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
    def __call__(
        self, obs: jax.Array | None, feature: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """(mu, log_std) of obs (B, ...); with "patch", `feature` (B, 64) skips the encoder."""
        _check_feature(self.architecture, feature)
        if shares_encoder(self.architecture):
            x = PatchEncoder(name="encoder")(obs) if feature is None else feature
            x = nn.relu(nn.Dense(_FEATURE_DIM)(x))
        elif self.architecture == "mlp":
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
    """One Q network: (obs (B, ...), action (B, A)) → Q (B,).

    With a shared-encoder architecture `obs` is the shared feature (B, 64): this is a head.
    """

    architecture: str = "mlp"
    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        if self.architecture == "mlp":
            x = _flatten(obs)
            x = jnp.concatenate([x, action], axis=-1)
            return MLP(self.hidden_sizes, output_size=1)(x)[..., 0]
        if shares_encoder(self.architecture):
            feature = obs
        else:
            feature = ConvEncoder(_CONV_CHANNELS[self.architecture], conv_activation=True)(obs)
        x = jnp.concatenate([feature, action], axis=-1)
        x = nn.relu(nn.Dense(x.shape[-1])(x))
        return nn.Dense(1)(x)[..., 0]


class TwinCritic(nn.Module):
    """Two independent critics (own encoders), params stacked on a leading axis of size 2.

    Returns Q of shape (2, B). With a shared-encoder architecture the two heads (params
    "heads", stacked) read one `PatchEncoder` (params "encoder"); `feature` (B, 64) skips it,
    so heads-only params (`heads_only`) suffice.
    """

    architecture: str = "mlp"
    hidden_sizes: Sequence[int] = (256, 256)
    num_critics: int = 2

    @nn.compact
    def __call__(
        self, obs: jax.Array | None, action: jax.Array, feature: jax.Array | None = None
    ) -> jax.Array:
        _check_feature(self.architecture, feature)
        ensemble = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        if shares_encoder(self.architecture):
            if feature is None:
                feature = PatchEncoder(name="encoder")(obs)
            return ensemble(self.architecture, self.hidden_sizes, name="heads")(feature, action)
        return ensemble(self.architecture, self.hidden_sizes)(obs, action)


def heads_only(critic_params: PyTree) -> PyTree:
    """The critic heads of shared-encoder `TwinCritic` params (what the target critics hold)."""
    return {"params": {"heads": critic_params["params"]["heads"]}}


def encode(critic_params: PyTree, obs: jax.Array) -> jax.Array:
    """The shared feature (B, 64) of obs (B, H, W, C) under shared-encoder critic params."""
    return PatchEncoder().apply({"params": critic_params["params"]["encoder"]}, obs)


def with_encoder(params: PyTree, encoder_source: PyTree) -> PyTree:
    """`params` (actor or critic) with its "encoder" entry taken from `encoder_source`."""
    inner = dict(params["params"])
    inner["encoder"] = encoder_source["params"]["encoder"]
    return {**params, "params": inner}


class ValueNetwork(nn.Module):
    """State-value network for PPO: obs (B, ...) → V (B,)."""

    architecture: str = "mlp"
    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        if self.architecture == "mlp":
            x = _flatten(obs)
            return MLP(self.hidden_sizes, output_size=1)(x)[..., 0]
        if shares_encoder(self.architecture):
            x = nn.relu(nn.Dense(_FEATURE_DIM)(PatchEncoder(name="encoder")(obs)))
            return nn.Dense(1)(x)[..., 0]
        x = ConvEncoder(_CONV_CHANNELS[self.architecture], conv_activation=True)(obs)
        x = nn.relu(nn.Dense(_FEATURE_DIM)(nn.relu(x)))
        return nn.Dense(1)(x)[..., 0]


def count_params(params) -> int:
    """Total number of scalar parameters in a pytree."""
    return int(sum(x.size for x in jax.tree.leaves(params)))
