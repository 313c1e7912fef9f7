"""Exported SAC policies: an actor that rebuilds from its directory alone (host side).

`save_policy` writes the actor's parameters with `asap_jax.checkpoint.save_params` and stores
beside them what rebuilds the network: the `SACConfig`, the observation spec and the action
size. `load_policy` reads that description, builds the actor with `make_sac` (its networks
only; no optimiser, critic state or replay), checks every parameter against it and returns a
`Policy`:

    policy = load_policy("runs/highway-cpu/policies/seed_0")  # experiments.evaluate --export
    actions = policy.act(obs, key, deterministic=True)   # (B, *obs_shape) -> (B, action_size)

A missing, unfinished, corrupt or foreign directory raises `FileValidationError` naming it.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap_jax import checkpoint
from asap_jax.agents.sac import SAC, SACConfig, make_sac
from asap_jax.files import READ_ERRORS, FileValidationError
from asap_jax.types import PyTree

POLICY_KIND = "sac_policy"
POLICY_VERSION = 1

# One observation: its shape, a shape/dtype struct, or a dict of either (which SAC refuses).
ObsSpec = tuple[int, ...] | jax.ShapeDtypeStruct | dict[str, Any]


class Policy(NamedTuple):
    """A deterministic-or-sampling SAC actor with its parameters.

    Attributes:
        params: the actor's flax parameters.
        config: the SAC settings it was built with (architecture, hidden sizes).
        obs_spec: one observation's shape and dtype (a `jax.ShapeDtypeStruct`).
        action_size: number of action dimensions, actions in (−1, 1).
        apply: `apply(params, obs, key, deterministic) -> actions`, the actor as a function of
            its parameters (`SAC.act`), e.g. for `jax.jit` with traced parameters.
        metadata: caller data saved with it.
    """

    params: PyTree
    config: SACConfig
    obs_spec: jax.ShapeDtypeStruct
    action_size: int
    apply: Callable[[PyTree, jax.Array, jax.Array, bool], jax.Array]
    metadata: dict[str, Any]

    def act(self, obs: jax.Array, key: jax.Array, deterministic: bool = False) -> jax.Array:
        """Actions (B, action_size) for observations (B, *obs_spec.shape): tanh of a sample,
        or tanh of the mean when `deterministic`."""
        return self.apply(self.params, obs, key, deterministic)


def _spec(obs_spec: ObsSpec, obs_dtype: Any) -> Any:
    """`obs_spec` as `jax.ShapeDtypeStruct`s (a dict of them for dict observations)."""
    if isinstance(obs_spec, dict):
        dtypes = obs_dtype if isinstance(obs_dtype, dict) else {}
        return {k: _spec(v, dtypes.get(k, obs_dtype)) for k, v in obs_spec.items()}
    if isinstance(obs_spec, jax.ShapeDtypeStruct):
        return obs_spec
    dtype = jnp.float32 if obs_dtype is None or isinstance(obs_dtype, dict) else obs_dtype
    return jax.ShapeDtypeStruct(tuple(int(d) for d in obs_spec), np.dtype(dtype))


def _spec_json(spec: jax.ShapeDtypeStruct) -> dict[str, Any]:
    return {"shape": list(spec.shape), "dtype": str(np.dtype(spec.dtype))}


def _spec_from_json(value: Any) -> jax.ShapeDtypeStruct:
    if not isinstance(value, dict) or set(value) != {"shape", "dtype"}:
        raise ValueError(f"{value!r} is not an observation spec (shape and dtype)")
    return jax.ShapeDtypeStruct(tuple(int(d) for d in value["shape"]), np.dtype(value["dtype"]))


def _sac(config: SACConfig, spec: Any, action_size: int) -> SAC:
    if isinstance(spec, dict):
        raise ValueError(
            f"SAC's networks take one observation array; this observation is a dict of "
            f"{sorted(spec)} (the highway env's 'both' mode). Use 'vector' or 'bev'."
        )
    return make_sac(config, spec.shape, spec.dtype, action_size)


def actor_template(sac: SAC, num_seeds: int | None = None) -> PyTree:
    """Shapes and dtypes (`jax.ShapeDtypeStruct`s) of the actor parameters of `sac`, with a
    leading seed axis of `num_seeds` if given; nothing is initialised."""
    dummy = jax.ShapeDtypeStruct((1, *sac.obs_shape), sac.obs_dtype)
    one = jax.eval_shape(sac.actor.init, jax.random.key(0), dummy)
    if num_seeds is None:
        return one
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((num_seeds, *x.shape), x.dtype), one)


def make_policy(sac: SAC, actor_params: PyTree, metadata: dict[str, Any] | None = None) -> Policy:
    """The actor of `sac` with `actor_params` (one actor, no seed axis).

    Raises:
        ValueError: `actor_params` do not fit the actor (another architecture, width,
            observation shape or action size).
    """
    want = {
        jax.tree_util.keystr(p): x
        for p, x in jax.tree_util.tree_leaves_with_path(actor_template(sac))
    }
    got = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_leaves_with_path(actor_params)}
    for name in sorted(set(want) | set(got)):
        w, g = want.get(name), got.get(name)
        if w is None or g is None or np.shape(g) != w.shape:
            raise ValueError(
                f"actor_params{name} is {'absent' if g is None else np.shape(g)}, the actor of "
                f"{sac.config.architecture!r} {sac.config.hidden_sizes} for observations "
                f"{sac.obs_shape} and {sac.action_size} actions "
                f"{'has no such leaf' if w is None else f'expects {w.shape}'}"
            )
    spec = jax.ShapeDtypeStruct(sac.obs_shape, np.dtype(sac.obs_dtype))
    return Policy(actor_params, sac.config, spec, sac.action_size, sac.act, metadata or {})


def save_policy(
    directory: str | os.PathLike,
    actor_params: PyTree,
    sac_config: SACConfig,
    obs_spec: ObsSpec,
    action_size: int,
    metadata: dict[str, Any] | None = None,
    *,
    obs_dtype: Any = None,
) -> Path:
    """Writes a policy directory that `load_policy` rebuilds from disk alone.

    Args:
        directory: where to write (replaced atomically if it exists).
        actor_params: one actor's parameters (e.g. `SACState.actor_params`, one seed's slice).
        sac_config: the SAC settings the actor was built with.
        obs_spec: one observation's shape (e.g. `env.observation_shape`) or a
            `jax.ShapeDtypeStruct`; a dict of them (the highway env's "both" mode) is refused,
            since SAC's networks take one observation array.
        action_size: number of action dimensions.
        metadata: JSON-serialisable caller data (e.g. the run and chunk it came from).
        obs_dtype: dtype of observations given by shape (e.g. `env.observation_dtype`;
            default float32).

    Returns:
        The directory.

    Raises:
        ValueError: the parameters do not fit the actor the config and specs describe, or the
            observation is a dict.
    """
    spec = _spec(obs_spec, obs_dtype)
    make_policy(_sac(sac_config, spec, action_size), actor_params)
    description = {
        "kind": POLICY_KIND,
        "version": POLICY_VERSION,
        "sac_config": dataclasses.asdict(sac_config),
        "obs_spec": _spec_json(spec),
        "action_size": int(action_size),
        "metadata": metadata or {},
    }
    return checkpoint.save_params(directory, actor_params, what="policy", metadata=description)


def load_policy(directory: str | os.PathLike) -> Policy:
    """The policy `save_policy` wrote to `directory`.

    Raises:
        FileValidationError: the directory is missing, unfinished, corrupt, not a policy, or
            describes an actor its parameters do not fit.
    """
    directory = Path(directory)
    description = checkpoint.read_params_metadata(directory, what="policy")["metadata"]
    if description.get("kind") != POLICY_KIND or description.get("version") != POLICY_VERSION:
        raise FileValidationError(
            f"{directory} holds saved parameters but no {POLICY_KIND} version {POLICY_VERSION} "
            f"description (kind {description.get('kind')!r}, version "
            f"{description.get('version')!r}); it is not a policy of this code"
        )
    try:
        raw = description["sac_config"]
        fields = {f.name for f in dataclasses.fields(SACConfig)}
        if not isinstance(raw, dict) or not set(raw) <= fields:
            raise ValueError(f"unknown SACConfig fields {sorted(set(raw) - fields)}")
        config = SACConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
        sac = _sac(config, _spec_from_json(description["obs_spec"]), description["action_size"])
    except (*READ_ERRORS, ValueError) as err:
        raise FileValidationError(
            f"{directory}: the policy description does not build an actor "
            f"({type(err).__name__}: {err})"
        ) from err
    params = checkpoint.load_params(directory, actor_template(sac), what="policy")
    return make_policy(sac, params, description.get("metadata"))
