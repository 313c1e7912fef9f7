"""The files the pipeline stages leave in a run directory: writing, fingerprints, validation.

Every artifact is written atomically (``asap_jax.io``), so a crash leaves the old file or none.
``demos.npz`` and ``recovered.npz`` carry the fingerprint of the settings that made them
(``demos_sections``, ``recovery_sections``); network files are checked leaf by leaf against this
run's networks. A reader refuses a foreign, truncated or outdated file with its path and what to
delete.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import jax
import numpy as np

from asap_jax import checkpoint as ckpt
from asap_jax import demos as demos_lib
from asap_jax.files import (
    READ_ERRORS,
    FileValidationError,
    canonical,
    check_fingerprint,
    fingerprint,
)
from asap_jax.io import to_jsonable, write_bytes_atomic
from experiments.presets import PipelineConfig

RECOVERED_FORMAT_VERSION = 1

# The files whose presence marks a stage as finished.
STAGE_ARTIFACTS = {
    "expert_rl": ("demos.npz",),
    "demos": ("demos.npz",),
    "recovery": ("recovered.npz",),
    "actor": ("actor_params",),
    "critic": ("critic_params",),
    "asap_rl": ("asap_rl/final_params", "asap_rl/history.json"),
    "evaluate": ("summary.json",),
}


def read_params(path: Path, template: Any, what: str = "network") -> Any:
    """Network parameters saved by `write_params` (an orbax parameter directory), checked
    against ``template`` (tree structure, every leaf's shape and dtype).

    Raises:
        FileValidationError: naming the file and the first mismatching leaf (e.g. a network of
            another width), or saying that it is truncated or not a network directory.
    """
    return ckpt.load_params(path, template, what=what)


def write_params(path: Path, params: Any, what: str = "network") -> None:
    """Saves network parameters atomically (`asap_jax.checkpoint.save_params`)."""
    ckpt.save_params(path, params, what=what)


def demos_sections(cfg: PipelineConfig) -> dict[str, Any]:
    """The settings ``demos.npz`` depends on (stored as its fingerprint)."""
    sections: dict[str, Any] = {
        "env": cfg.env,
        "env_params": cfg.env_params,
        "seed": cfg.seed,
        "horizon": cfg.horizon,
        "expert": cfg.expert,
        "demo_episodes": cfg.demo_episodes,
        "demo_max_steps": cfg.demo_max_steps,
        "demo_successful_only": cfg.demo_successful_only,
    }
    if cfg.expert == "rule":
        sections["rule_expert"] = cfg.rule_expert
    else:
        sections.update(expert_train=cfg.expert_train or cfg.train, sac=cfg.sac, skill=cfg.skill)
    return canonical(to_jsonable(sections))


def recovery_sections(cfg: PipelineConfig, action_size: int) -> dict[str, Any]:
    """The settings ``recovered.npz`` depends on (stored as its fingerprint)."""
    return canonical(
        to_jsonable(
            {
                "demos": demos_sections(cfg),
                "skill": cfg.skill,
                "action_size": action_size,
                "recovery": cfg.recovery,
                "recovery_batch": cfg.recovery_batch,
            }
        )
    )


def write_recovered(path: Path, data: dict[str, np.ndarray], sections: dict[str, Any]) -> None:
    """``recovered.npz`` atomically, with its format version and configuration fingerprint."""
    meta = {
        "format_version": RECOVERED_FORMAT_VERSION,
        "fingerprint": fingerprint(sections),
        "config": sections,
    }
    buffer = io.BytesIO()
    np.savez(buffer, **data, meta=np.asarray(json.dumps(meta)))
    write_bytes_atomic(path, buffer.getvalue())


def read_recovered(
    path: Path,
    sections: dict[str, Any],
    *,
    action_size: int,
    skill: str,
    demos: demos_lib.Demonstrations,
) -> dict[str, np.ndarray]:
    """``recovered.npz``, validated against this run: arrays and shapes (``action_size``
    parameters per segment, segments inside ``demos``), format version and fingerprint.

    Raises:
        FileValidationError: naming the file, what is wrong and what to delete.
    """
    redo = "recover the skills again"
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except READ_ERRORS as err:
        raise FileValidationError(
            f"{path} is not a readable recovery file ({type(err).__name__}: {err}); it is "
            f"truncated or corrupt: delete it to {redo}."
        ) from err
    _check_recovered_arrays(path, data, action_size=action_size, skill=skill, demos=demos)
    if "meta" not in data:
        raise FileValidationError(
            f"{path} was written by an older version of asap-jax (no format version or "
            f"configuration fingerprint); delete it to {redo}."
        )
    try:
        meta = json.loads(str(data.pop("meta")))
    except (ValueError, TypeError) as err:
        raise FileValidationError(f"{path} has unreadable metadata ({err}); delete it.") from err
    if not isinstance(meta, dict) or meta.get("format_version") != RECOVERED_FORMAT_VERSION:
        version = meta.get("format_version") if isinstance(meta, dict) else None
        raise FileValidationError(
            f"{path} has format version {version!r}; this asap-jax reads version "
            f"{RECOVERED_FORMAT_VERSION}. Delete it to {redo}."
        )
    check_fingerprint(path, meta, sections, redo=redo)
    return data


def _check_recovered_arrays(
    path: Path,
    data: dict[str, np.ndarray],
    *,
    action_size: int,
    skill: str,
    demos: demos_lib.Demonstrations,
) -> None:
    redo = "recover the skills again"
    missing = [k for k in ("episode", "index", "action", "error") if k not in data]
    if missing:
        raise FileValidationError(
            f"{path} lacks the arrays {', '.join(missing)}: it is not a recovery file; delete "
            f"it to {redo}."
        )
    action = data["action"]
    m = len(data["episode"])
    if action.ndim != 2 or action.dtype.kind != "f" or action.shape[0] != m:
        raise FileValidationError(
            f"{path}: action is {action.dtype}{list(action.shape)}, expected float ({m}, "
            f"{action_size}); delete it to {redo}."
        )
    if action.shape[1] != action_size:
        raise FileValidationError(
            f"{path} holds {action.shape[1]}-parameter skills, but this run's {skill!r} skills "
            f"have {action_size} parameters: it was made by another configuration. Delete it "
            f"to {redo}."
        )
    for name in ("index", "error"):
        if data[name].shape != (m,):
            raise FileValidationError(
                f"{path}: {name} has shape {data[name].shape}, expected ({m},); delete it to "
                f"{redo}."
            )
    num_scenes = jax.tree_util.tree_leaves(demos.scenes)[0].shape[1]
    if m and (
        data["episode"].min() < 0
        or data["episode"].max() >= demos.num_episodes
        or data["index"].min() < 0
        or data["index"].max() >= num_scenes
    ):
        raise FileValidationError(
            f"{path} refers to segments outside this run's demonstrations ({demos.num_episodes} "
            f"episodes of {num_scenes} skills): it belongs to other demonstrations. Delete it "
            f"to {redo}."
        )


def stage_finished(run_dir: Path, stage: str) -> bool:
    """Whether ``stage``'s artifact is in ``run_dir`` (it will be read, not recomputed)."""
    return all((run_dir / a).exists() for a in STAGE_ARTIFACTS[stage])


def unfinished_chunks(ckpt_dir: Path, num_chunks: int) -> int | None:
    """Chunks of the newest checkpoint in ``ckpt_dir`` if fewer than ``num_chunks``, else None
    (no checkpoint, or a finished run)."""
    latest = ckpt.latest_checkpoint(ckpt_dir)
    if latest is None:
        return None
    done = int(latest.name.removeprefix("chunk_"))
    return done if done < num_chunks else None
