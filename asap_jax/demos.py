"""Expert demonstrations: collection, files, and their cut into skill segments.

A ``Demonstrations`` set holds, per episode, the ego's world states at every 0.1-s simulation
step, the controls that produced them (NaN where the expert moved the ego by skills) and the
scene state at every skill boundary (every ``horizon`` steps). Observations are not stored: they
are rendered from the scenes when a dataset is built, so one file serves any observation mode
and stays small (a scene is ~6 KB; a 200 × 200 × 5 BEV is 200 KB).

Files are ``.npz`` archives written atomically (temp file + rename) with a format version and
JSON metadata; ``load`` validates shapes, dtypes, version and consistency and says what is wrong.
A file saved with ``config`` (the settings that produced it) carries their fingerprint, and
``load`` with ``config`` refuses a file made with other settings (or by an older version).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap_jax.files import (
    READ_ERRORS,
    FileValidationError,
    canonical,
    check_fingerprint,
    fingerprint,
)
from envs import validation
from envs.ego import bicycle_step
from envs.highway import expert as highway_expert
from envs.highway.expert import RuleExpertConfig
from envs.junction import expert as junction_expert
from envs.junction.expert import JunctionExpertConfig

FORMAT_VERSION = 1
STATE_COLUMNS = ("x", "y", "heading", "speed", "accel")  # world frame, m, rad, m/s, m/s²


class DemoFileError(FileValidationError):
    """A demonstration file is missing, corrupt, of another format version or inconsistent."""


@dataclasses.dataclass
class Demonstrations:
    """Expert demonstrations (host NumPy arrays).

    Attributes:
        states: (E, S, 5) float32 ego world states [x, y, heading, speed, accel] at steps
            0..S-1 (step 0 is the reset state); rows past ``lengths`` are padding.
        controls: (E, S - 1, 2) float32 [steer, accel] applied before step k + 1 (NaN when the
            expert drove by skills).
        lengths: (E,) int32 valid states per episode (the reset state included).
        success: (E,) bool, the episode reached the destination without a collision.
        scenes: the scene state (``envs.EnvState``, ``envs.junction.state.JunctionState``)
            with leaves of shape (E, K, ...): the scene at steps 0, h, 2h, ...
            (h = ``horizon``), K = ceil((S - 1) / h).
        horizon: steps between stored scenes (the skill length of the segments).
        metadata: free-form JSON-able description (expert, env config, seed, ...).
    """

    states: np.ndarray
    controls: np.ndarray
    lengths: np.ndarray
    success: np.ndarray
    scenes: Any
    horizon: int
    metadata: dict[str, Any]

    @property
    def num_episodes(self) -> int:
        """Number of episodes E."""
        return int(self.states.shape[0])

    def num_segments(self) -> int:
        """Number of complete ``horizon``-step segments over all episodes."""
        return int(np.sum((self.lengths - 1) // self.horizon))

    def select(self, mask: np.ndarray) -> Demonstrations:
        """The episodes where ``mask`` (E,) is true."""
        mask = np.asarray(mask, bool)
        return dataclasses.replace(
            self,
            states=self.states[mask],
            controls=self.controls[mask],
            lengths=self.lengths[mask],
            success=self.success[mask],
            scenes=jax.tree_util.tree_map(lambda x: np.asarray(x)[mask], self.scenes),
        )


# ---------------------------------------------------------------------------------- collection


def _ego_row(state: Any) -> jax.Array:
    e = state.ego
    return jnp.stack([e.x, e.y, e.heading, e.speed, e.accel])


def _finish(states, controls, active, success, scenes, horizon, metadata) -> Demonstrations:
    """Device outputs of a collection scan (time-major per episode) to ``Demonstrations``."""
    states, controls, active, success, scenes = jax.device_get(
        (states, controls, active, success, scenes)
    )
    lengths = 1 + np.sum(active, axis=1).astype(np.int32)
    return Demonstrations(
        states=np.asarray(states, np.float32),
        controls=np.asarray(controls, np.float32),
        lengths=lengths,
        success=np.asarray(success, bool),
        scenes=scenes,
        horizon=int(horizon),
        metadata=metadata,
    )


ExpertConfig = RuleExpertConfig | JunctionExpertConfig


class RuleDriver(NamedTuple):
    """A scenario's rule-based expert, ready to roll out.

    Attributes:
        config: its settings (defaults filled in).
        memory0: what it carries into the first step (a pytree).
        act: ``act(state, memory, key) -> (action, memory)``, one perturbed control action.
    """

    config: ExpertConfig
    memory0: Any
    act: Callable[[Any, Any, jax.Array], tuple[jax.Array, Any]]


def rule_driver(env: Any, expert: ExpertConfig | None = None) -> RuleDriver:
    """The rule-based expert of ``env``'s scenario.
    The highway's expert (``envs.highway.expert``)
       takes a ``RuleExpertConfig``, the roundabout's and intersection's
       (``envs.junction.expert``) a ``JunctionExpertConfig``; None gives the scenario's defaults.

       Raises:
           ValueError: ``expert`` is the other scenario family's settings.
    """
    from envs.junction.env import JunctionEnv

    scene_env = getattr(env, "unwrapped", env)
    junction = isinstance(scene_env, JunctionEnv)
    wanted = JunctionExpertConfig if junction else RuleExpertConfig
    expert = wanted() if expert is None else expert
    if not isinstance(expert, wanted):
        raise ValueError(
            f"the rule expert of {type(scene_env).__name__} takes a {wanted.__name__}, got "
            f"{type(expert).__name__}."
        )
    if junction:

        def act(state, memory, key):
            return junction_expert.expert_action(scene_env, expert, state, memory, key)

        return RuleDriver(expert, junction_expert.initial_memory(), act)

    def act(state, memory, key):
        return highway_expert.expert_action(scene_env.config, expert, state, memory, key)

    return RuleDriver(expert, jnp.asarray(-1, jnp.int32), act)


def _expert_step(env: Any, driver: RuleDriver, params: Any) -> Callable:
    """One 0.1-s step of ``driver`` in ``env`` as a ``lax.scan`` body: ``((state, memory),
    key) -> ((state, memory), (ego row (5,), action (2,), active))``, ``active`` false once
    the episode had ended before the step."""
    cfg = env.config

    def sim(carry, key):
        state, memory = carry
        act_key, step_key = jax.random.split(key)
        action, memory = driver.act(state, memory, act_key)
        was_done = state.done
        state, *_ = env.transition(step_key, state, lambda e: bicycle_step(cfg, e, action), params)
        return (state, memory), (_ego_row(state), action, ~was_done)

    return sim


def collect_rule_expert(
    env: Any,
    params: Any,
    key: jax.Array,
    *,
    num_episodes: int,
    horizon: int,
    max_steps: int,
    expert: ExpertConfig | None = None,
) -> Demonstrations:
    """Roll out the rule-based expert in control space (vmapped episodes, one jitted scan).

    Args:
        env: the control-space environment (``envs.make("highway" | "roundabout" |
            "intersection")``).
        params: environment parameters.
        key: PRNG key (episodes and perturbations).
        num_episodes: episodes to run in parallel.
        horizon: steps between stored scenes (the skill length used later).
        max_steps: step budget per episode (rounded up to a multiple of ``horizon``); episodes
            that have not ended by then are kept as they are (``success`` false).
        expert: the scenario's expert settings, action perturbation included
            (``rule_driver``); its defaults if None.

    Returns:
        ``Demonstrations`` with real controls.

    Raises:
        ValueError: a count below 1, or the other scenario family's expert settings.
    """
    for name, value in (
        ("num_episodes", num_episodes),
        ("horizon", horizon),
        ("max_steps", max_steps),
    ):
        validation.check_int("collect_rule_expert", name, value, lo=1)
    driver = rule_driver(env, expert)
    num_blocks = -(-max_steps // horizon)
    sim = _expert_step(env, driver, params)

    def episode(k):
        reset_key, run_key = jax.random.split(k)
        state = env.reset_state(reset_key, params)

        def block(carry, bk):
            scene = carry[0]
            carry, out = jax.lax.scan(sim, carry, jax.random.split(bk, horizon))
            return carry, (scene, *out)

        (final, _), (scenes, rows, actions, active) = jax.lax.scan(
            block, (state, driver.memory0), jax.random.split(run_key, num_blocks)
        )
        rows = jnp.concatenate([_ego_row(state)[None], rows.reshape(-1, 5)])
        success = final.arrived & ~final.crashed & ~final.out_of_road
        return rows, actions.reshape(-1, 2), active.reshape(-1), success, scenes

    states, controls, active, success, scenes = jax.jit(jax.vmap(episode))(
        jax.random.split(key, num_episodes)
    )
    controls = jnp.where(active[..., None], controls, jnp.nan)
    meta = {
        "expert": "rule",
        "expert_config": dataclasses.asdict(driver.config),
        "max_steps": int(num_blocks * horizon),
    }
    return _finish(states, controls, active, success, scenes, horizon, meta)


def _reset_batch(skill_env: Any, params: Any, key: jax.Array, num: int) -> tuple[Any, Any]:
    """``num`` episodes' first scenes and observations, from the keys ``split(key, num)``."""
    states = jax.vmap(skill_env.reset_state, in_axes=(0, None))(jax.random.split(key, num), params)
    return states, jax.vmap(skill_env.observe, in_axes=(0, None))(states, params)


def collect_skill_agent(
    skill_env: Any,
    params: Any,
    key: jax.Array,
    policy_fn: Any,
    *,
    num_episodes: int,
    max_decisions: int,
) -> Demonstrations:
    """Roll out a skill-space policy (e.g. a trained No-Prior agent, the paper's RL expert).

    Args:
        skill_env: ``asap_jax.skill_env.SkillEnv``.
        params: environment parameters.
        key: PRNG key.
        policy_fn: ``(obs (B, ...), key) -> actions (B, k)``; deterministic for the paper's
            expert (tanh of the mean).
        num_episodes: parallel episodes.
        max_decisions: skill budget per episode.

    Returns:
        ``Demonstrations`` with NaN controls (the ego follows skills, not controls).
    """
    validation.check_int("collect_skill_agent", "num_episodes", num_episodes, lo=1)
    validation.check_int("collect_skill_agent", "max_decisions", max_decisions, lo=1)
    horizon = skill_env.horizon

    def run(k):
        reset_key, run_key = jax.random.split(k)
        states0, obs0 = _reset_batch(skill_env, params, reset_key, num_episodes)

        def body(carry, sk):
            state, obs = carry
            act_key, step_key = jax.random.split(sk)
            actions = policy_fn(obs, act_key)
            was_done = state.done
            obs, nxt, *_, info = jax.vmap(skill_env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(step_key, num_episodes), state, actions, params
            )
            steps = jnp.arange(horizon)[None, :] < info["sim_steps"][:, None]
            return (nxt, obs), (state, info["executed"], ~was_done[:, None] & steps)

        (final, _), (scenes, rows, active) = jax.lax.scan(
            body, (states0, obs0), jax.random.split(run_key, max_decisions)
        )
        # Time-major (D, E, ...) to episode-major (E, D, ...).
        scenes = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), scenes)
        rows = jnp.swapaxes(rows, 0, 1).reshape(num_episodes, -1, 5)
        active = jnp.swapaxes(active, 0, 1).reshape(num_episodes, -1)
        rows = jnp.concatenate([jax.vmap(_ego_row)(states0)[:, None], rows], axis=1)
        success = final.arrived & ~final.crashed & ~final.out_of_road
        return rows, active, success, scenes

    states, active, success, scenes = jax.jit(run)(key)
    controls = jnp.full((*active.shape, 2), jnp.nan, jnp.float32)
    meta = {"expert": "skill_agent", "max_decisions": int(max_decisions)}
    return _finish(states, controls, active, success, scenes, horizon, meta)


def make_relabeller(
    skill_env: Any,
    params: Any,
    act: Callable[[Any, jax.Array, jax.Array], jax.Array],
    *,
    num_episodes: int,
    max_decisions: int,
    expert: ExpertConfig | None = None,
) -> Callable[[Any, jax.Array], Demonstrations]:
    """DAgger's data: the states a skill-space policy visits, each labelled by the rule expert.

    The policy drives (``skill_env``, vmapped episodes, one jitted scan that stops working once
    every episode has ended). At every decision the scenario's rule expert (``rule_driver``,
    fresh memory) drives a copy of the scene for one skill, ``horizon`` simulation steps with
    the traffic; the states it reaches are the label of the scene where it started. The
    policy's own skill then moves the episode on. The result holds one single-segment episode
    per decision taken before the episode ended, so ``segments`` and the recovery treat it like
    any demonstration set; a label whose copy ended inside the skill (the expert crashed or
    arrived) is shorter than one segment and so yields none.

    Args:
        skill_env: ``asap_jax.skill_env.SkillEnv`` over a scene environment.
        params: environment parameters.
        act: ``act(policy_params, obs (B, ...), key) -> actions (B, k)``.
        num_episodes: parallel episodes.
        max_decisions: skill budget per episode.
        expert: the labelling expert's settings (its ``noise_std`` perturbs the labels; DAgger
            wants 0); the scenario's defaults if None.

    Returns:
        ``relabel(policy_params, key) -> Demonstrations``, compiled once (the parameters are
        traced): episodes of ``horizon + 1`` states (the visited one, then the expert's), the
        expert's controls, ``success`` true where the label's copy neither crashed nor left
        the road, and in ``metadata`` the policy's own ``policy_success`` and
        ``policy_collision`` rates over its episodes.

    Raises:
        ValueError: a count below 1, or the other scenario family's expert settings.
    """
    validation.check_int("make_relabeller", "num_episodes", num_episodes, lo=1)
    validation.check_int("make_relabeller", "max_decisions", max_decisions, lo=1)
    driver = rule_driver(skill_env, expert)
    horizon = skill_env.horizon
    sim = _expert_step(skill_env, driver, params)

    def label(state, k):
        """The expert's ``horizon`` steps from ``state``: (T, 5) rows, (T, 2) controls, (T,)
        active, and whether the copy ended without a crash or leaving the road."""
        (end, _), out = jax.lax.scan(sim, (state, driver.memory0), jax.random.split(k, horizon))
        return (*out, ~end.crashed & ~end.out_of_road)

    def run(policy_params, k):
        reset_key, run_key = jax.random.split(k)
        states0, obs0 = _reset_batch(skill_env, params, reset_key, num_episodes)

        def work(carry, dk):
            state, obs = carry
            label_key, act_key, step_key = jax.random.split(dk, 3)
            rows, controls, active, clean = jax.vmap(label)(
                state, jax.random.split(label_key, num_episodes)
            )
            visited = ~state.done
            actions = act(policy_params, obs, act_key)
            obs, nxt, *_ = jax.vmap(skill_env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(step_key, num_episodes), state, actions, params
            )
            start = jax.vmap(_ego_row)(state)
            rows = jnp.concatenate([start[:, None], rows], axis=1)
            active = active & visited[:, None]
            return (nxt, obs), (state, rows, controls, active, clean, visited)

        # Once every episode has ended, the decisions left cost nothing (the branch is
        # skipped) and label nothing (``visited`` is false).
        shapes = jax.eval_shape(work, (states0, obs0), run_key)[1]

        def idle(carry, dk):
            return carry, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        def body(carry, dk):
            return jax.lax.cond(jnp.all(carry[0].done), idle, work, carry, dk)

        (final, _), out = jax.lax.scan(
            body, (states0, obs0), jax.random.split(run_key, max_decisions)
        )
        outcome = {
            "policy_success": jnp.mean(final.arrived & ~final.crashed & ~final.out_of_road),
            "policy_collision": jnp.mean(final.crashed | final.out_of_road),
        }
        # (D, E, ...) -> (D * E, ...): decisions of all episodes, one label each.
        return jax.tree_util.tree_map(lambda x: x.reshape(-1, *x.shape[2:]), out), outcome

    compiled = jax.jit(run)
    meta = {
        "expert": "rule_relabelled",
        "expert_config": dataclasses.asdict(driver.config),
        "episodes": int(num_episodes),
        "max_decisions": int(max_decisions),
    }

    def relabel(policy_params: Any, key: jax.Array) -> Demonstrations:
        out, outcome = jax.device_get(compiled(policy_params, key))
        scenes, rows, controls, active, clean, visited = out
        pick = lambda x: np.asarray(x)[visited]
        scenes = jax.tree_util.tree_map(lambda x: pick(x)[:, None], scenes)
        active = pick(active)
        controls = np.where(active[..., None], pick(controls), np.nan)
        metadata = dict(meta, **{k: float(v) for k, v in outcome.items()})
        return _finish(pick(rows), controls, active, pick(clean), scenes, horizon, metadata)

    return relabel


# ------------------------------------------------------------------------------------- files


def _flatten_scenes(scenes: Any) -> dict[str, np.ndarray]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(scenes)
    return {"scene/" + jax.tree_util.keystr(path): np.asarray(x) for path, x in leaves}


def save(demos: Demonstrations, path: str | os.PathLike, config: Any = None) -> Path:
    """Write ``demos`` to ``path`` (``.npz``) atomically; returns the path.

    Args:
        demos: the demonstrations.
        path: the file.
        config: JSON-able settings that produced them (environment, expert, ...); stored with
            their fingerprint, so that ``load(..., config=...)`` can refuse foreign files.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(
        demos.metadata,
        format_version=FORMAT_VERSION,
        horizon=demos.horizon,
        state_columns=list(STATE_COLUMNS),
        saved_unix_time=time.time(),
    )
    if config is not None:
        meta.update(config=canonical(config), fingerprint=fingerprint(config))
    arrays = {
        "states": demos.states,
        "controls": demos.controls,
        "lengths": demos.lengths,
        "success": demos.success,
        "metadata": np.asarray(json.dumps(meta, default=str)),
        **_flatten_scenes(demos.scenes),
    }
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load(path: str | os.PathLike, scene_template: Any, config: Any = None) -> Demonstrations:
    """Read and validate a demonstration file written by ``save``.

    Args:
        path: the ``.npz`` file.
        scene_template: one scene state (e.g. ``env.reset_state(key, params)``) giving the
            expected structure and per-scene shapes of the stored scenes.
        config: if given, the settings the file must have been saved with (``save``'s
            ``config``); a file without a fingerprint (older versions) is refused too.

    Raises:
        DemoFileError: missing or unreadable file, wrong format version, missing arrays,
            shapes that do not fit together or do not fit the environment, or another
            configuration.
    """
    path = Path(path)
    if not path.is_file():
        raise DemoFileError(f"demonstration file {path} does not exist.")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except READ_ERRORS as err:  # zipfile, OSError, EOFError, ValueError: "not a readable npz"
        raise DemoFileError(
            f"{path} is not a readable demonstration file ({type(err).__name__}: {err}); it is "
            "truncated or corrupt: delete it to collect the demonstrations again."
        ) from err
    for name in ("states", "controls", "lengths", "success", "metadata"):
        if name not in data:
            raise DemoFileError(
                f"{path} lacks the array {name!r}: it is not a demonstration file; delete it to "
                "collect the demonstrations again."
            )
    try:
        meta = json.loads(str(data["metadata"]))
    except (ValueError, TypeError) as err:  # JSONDecodeError is a ValueError
        raise DemoFileError(f"{path} has unreadable metadata ({err}).") from err
    if not isinstance(meta, dict):
        raise DemoFileError(f"{path} has metadata of type {type(meta).__name__}, not a dict.")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise DemoFileError(
            f"{path} has format version {version!r}; this asap-jax reads version "
            f"{FORMAT_VERSION}. Collect the demonstrations again."
        )
    states, controls = data["states"], data["controls"]
    lengths, success = data["lengths"], data["success"]
    for name, kinds in (("states", "f"), ("controls", "f"), ("lengths", "iu"), ("success", "b")):
        if data[name].dtype.kind not in kinds:
            raise DemoFileError(f"{path}: {name} has dtype {data[name].dtype}; is it a demo file?")
    if states.ndim != 3 or states.shape[-1] != len(STATE_COLUMNS):
        raise DemoFileError(f"{path}: states must be (E, S, 5), got {states.shape}.")
    e, s = states.shape[:2]
    if controls.shape != (e, s - 1, 2):
        raise DemoFileError(f"{path}: controls must be {(e, s - 1, 2)}, got {controls.shape}.")
    if lengths.shape != (e,) or success.shape != (e,):
        raise DemoFileError(f"{path}: lengths and success must be ({e},).")
    if np.any(lengths < 1) or np.any(lengths > s):
        raise DemoFileError(f"{path}: lengths must lie in [1, {s}].")
    if not np.all(np.isfinite(states[np.arange(s)[None, :] < lengths[:, None]])):
        raise DemoFileError(f"{path}: states hold non-finite values inside the episodes.")
    if config is not None:
        check_fingerprint(path, meta, config, redo="recollect them", error=DemoFileError)
    horizon = meta.get("horizon", 0)
    horizon = horizon if isinstance(horizon, int) and not isinstance(horizon, bool) else 0
    if horizon < 1:
        raise DemoFileError(f"{path}: metadata has no valid horizon ({meta.get('horizon')!r}).")
    num_scenes = -(-(s - 1) // horizon)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(scene_template)
    restored = []
    for key_path, leaf in leaves:
        name = "scene/" + jax.tree_util.keystr(key_path)
        if name not in data:
            raise DemoFileError(
                f"{path} lacks the scene array {name!r}: it was written for another "
                "environment version."
            )
        want = (e, num_scenes, *np.shape(leaf))
        if data[name].shape != want:
            raise DemoFileError(
                f"{path}: scene array {name!r} has shape {data[name].shape}, the environment "
                f"needs {want} (different lane count, vehicle slots or history length?)."
            )
        restored.append(data[name].astype(np.asarray(leaf).dtype))
    scenes = jax.tree_util.tree_unflatten(treedef, restored)
    for k in ("format_version", "saved_unix_time"):
        meta.pop(k, None)
    return Demonstrations(
        states=states.astype(np.float32),
        controls=controls.astype(np.float32),
        lengths=lengths.astype(np.int32),
        success=success.astype(bool),
        scenes=scenes,
        horizon=horizon,
        metadata=meta,
    )


# ---------------------------------------------------------------------------------- segments


def segments(demos: Demonstrations) -> dict[str, np.ndarray]:
    """Cut every episode into consecutive ``horizon``-step segments.

    Returns:
        A dict of host arrays over the M segments: ``episode`` (M,), ``index`` (M,) segment
        number in its episode (its scene is ``scenes[episode, index]``), ``world`` (M, T + 1, 5)
        world states from the segment's start state on.
    """
    h = demos.horizon
    episode, index = [], []
    for ep, length in enumerate(demos.lengths):
        n = (int(length) - 1) // h
        episode.extend([ep] * n)
        index.extend(range(n))
    episode = np.asarray(episode, np.int32)
    index = np.asarray(index, np.int32)
    steps = index[:, None] * h + np.arange(h + 1)[None, :]
    world = demos.states[episode[:, None], steps]
    return {"episode": episode, "index": index, "world": world}
