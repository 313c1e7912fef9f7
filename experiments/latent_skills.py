"""Latent skills of the TaEc-RL and SPiRL baselines: ``python -m experiments.latent_skills``.

``--kind taec`` (TaEc-RL, Zhou et al. 2022): trains the trajectory VAE on task-agnostic
trajectories (random controls through the ego's bicycle from random start speeds).

``--kind spirl`` (SPiRL, Pertsch et al. 2020): collects rule-expert demonstrations on the
highway, trains the VAE on their T-step windows, encodes every window and fits the skill prior
p(z|s) (an ``agents.networks.Actor``, usable as SAC's ``prior_actor_params`` with
``prior_kl=True``) on (observation at the window's start, z).

Writes to ``--out``: ``vae_params/`` (orbax, via ``asap_jax.checkpoint.save_params``, with the
``VAEConfig`` in its metadata), for spirl ``prior_params/``, and ``latent_skills.json`` (settings,
training histories, the held-out reconstruction error in m); every file is written atomically.
``load_vae(out / "vae_params")`` reads the VAE back.
"""

from __future__ import annotations

import dataclasses
import shlex
import sys
import time
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import envs
from asap_jax import checkpoint as ckpt
from asap_jax.demos import collect_rule_expert
from asap_jax.io import write_json_atomic
from asap_jax.latent import data as data_lib
from asap_jax.latent import prior as prior_lib
from asap_jax.latent import vae
from envs import validation

SUMMARY_NAME = "latent_skills.json"  # written last: its presence marks a finished run
VAE_WHAT = "trajectory VAE"
PRIOR_WHAT = "SPiRL skill prior"


@dataclasses.dataclass(frozen=True)
class LatentSkillsCommand:
    """Train the latent skills (trajectory VAE, and for SPiRL the skill prior).

    Attributes:
        kind: "taec" (task-agnostic trajectories) or "spirl" (demonstrations and a prior).
        out: output folder.
        seed: PRNG seed of data, training and splits.
        horizon: T, simulation steps per skill (the original: 10).
        num_steps: VAE updates.
        batch_size: VAE minibatch size.
        beta: weight of the VAE's KL term (m² per nat).
        learning_rate: VAE Adam step size.
        num_trajectories: task-agnostic trajectories (taec).
        control_hold_steps: steps each random control is held (taec).
        demo_episodes: rule-expert episodes (spirl).
        demo_max_steps: simulation steps per expert episode (spirl).
        prior_steps: prior updates (spirl).
        prior_hidden_sizes: the prior's MLP widths: those of the SAC actor it will regularise.
    """

    kind: Literal["taec", "spirl"]
    out: str
    seed: int = 0
    horizon: int = 10
    num_steps: int = 3000
    batch_size: int = 256
    beta: float = 1e-3
    learning_rate: float = 2e-3
    num_trajectories: int = 8192
    control_hold_steps: int = 5
    demo_episodes: int = 64
    demo_max_steps: int = 400
    prior_steps: int = 2000
    prior_hidden_sizes: tuple[int, ...] = (256, 256)

    def __post_init__(self):
        owner = "LatentSkillsCommand"
        validation.check_choice(owner, "kind", self.kind, ("taec", "spirl"))
        validation.check_int(owner, "seed", self.seed, lo=0, hi=2**31 - 1)
        for name in ("demo_episodes", "demo_max_steps", "num_trajectories"):
            validation.check_int(owner, name, getattr(self, name), lo=2)
        for name in ("horizon", "num_steps", "batch_size", "control_hold_steps", "prior_steps"):
            validation.check_int(owner, name, getattr(self, name), lo=1)
        out = Path(self.out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"{owner}.out must be a folder; {self.out!r} is a file.")


def _eval_every(num_steps: int) -> int:
    """Ten history rows where the step count allows it, else one."""
    return num_steps // 10 if num_steps >= 10 and num_steps % 10 == 0 else num_steps


def save_vae(path: Path, params: vae.VAEParams, metadata: dict) -> Path:
    """Write the VAE (encoder and decoder) atomically; its config goes into the metadata."""
    meta = dict(metadata, vae_config=dataclasses.asdict(params.config))
    tree = {"encoder": params.encoder, "decoder": params.decoder}
    return ckpt.save_params(path, tree, what=VAE_WHAT, metadata=meta)


def load_vae(path: str | Path) -> vae.VAEParams:
    """The VAE ``save_vae`` wrote, checked leaf by leaf against its stored config.

    Raises:
        asap_jax.files.FileValidationError: missing, unfinished or mismatching parameters.
    """
    meta = ckpt.read_params_metadata(path, what=VAE_WHAT)["metadata"]
    config = vae.VAEConfig(**meta["vae_config"])
    template = vae.init_vae(config, jax.random.PRNGKey(0))
    tree = ckpt.load_params(
        path, {"encoder": template.encoder, "decoder": template.decoder}, what=VAE_WHAT
    )
    return vae.VAEParams(config=config, encoder=tree["encoder"], decoder=tree["decoder"])


def _history(history: dict) -> dict[str, list[float]]:
    return {k: np.asarray(v).tolist() for k, v in jax.device_get(history).items()}


def run(args: LatentSkillsCommand, command: str) -> dict:
    """Train and save; returns the summary written to ``latent_skills.json``."""
    out = Path(args.out)
    start = time.perf_counter()
    key = jax.random.PRNGKey(args.seed)
    data_key, vae_key, prior_key = jax.random.split(key, 3)
    env, env_params = envs.make("highway")
    model = vae.VAEConfig.for_env(env.config, horizon=args.horizon)
    train_config = vae.VAETrainConfig(
        model=model,
        beta=args.beta,
        learning_rate=args.learning_rate,
        batch_size=args.batch_size,
        num_steps=args.num_steps,
        eval_every=_eval_every(args.num_steps),
    )
    summary: dict = {"kind": args.kind, "command": command, "vae_train_config": train_config}
    if args.kind == "taec":
        sampler = data_lib.TaskAgnosticConfig(
            num_trajectories=args.num_trajectories,
            horizon=args.horizon,
            control_hold_steps=args.control_hold_steps,
        )
        data = data_lib.sample_task_agnostic(data_key, env.config, sampler)
        summary["data"] = {"source": "task_agnostic", "config": sampler}
        windows = None
    else:
        print(f"collecting {args.demo_episodes} rule-expert episodes ...", flush=True)
        demos = collect_rule_expert(
            env,
            env_params,
            data_key,
            num_episodes=args.demo_episodes,
            horizon=args.horizon,
            max_steps=args.demo_max_steps,
        )
        windows = data_lib.demo_windows(demos)
        data = windows.data
        summary["data"] = {
            "source": "rule_expert",
            "episodes": demos.num_episodes,
            "success_rate": float(np.mean(demos.success)),
            "windows": int(data.traj.shape[0]),
        }
    num = int(data.traj.shape[0])
    print(f"training the VAE on {num} trajectories ({args.num_steps} updates) ...", flush=True)
    vae_params, history = vae.train_vae(train_config, data, vae_key)
    history = _history(history)
    error_m = history["eval/reconstruction_error_m"][-1]
    summary.update(
        vae_history=history,
        heldout_trajectories=vae.holdout_size(num, train_config.holdout_fraction),
        heldout_reconstruction_error_m=error_m,
    )
    save_vae(out / "vae_params", vae_params, {"kind": args.kind, "seed": args.seed})
    if windows is not None:
        scenes = jax.tree_util.tree_map(
            lambda x: jnp.asarray(x)[windows.episode, windows.index], demos.scenes
        )
        obs = jax.jit(jax.vmap(env.observe, in_axes=(0, None)))(scenes, env_params)
        latents = prior_lib.latent_targets(vae_params, data)
        prior_config = prior_lib.PriorConfig(
            latent_dim=model.latent_dim,
            hidden_sizes=args.prior_hidden_sizes,
            num_steps=args.prior_steps,
            eval_every=_eval_every(args.prior_steps),
        )
        print(f"training the skill prior on {num} (observation, z) pairs ...", flush=True)
        prior_params, prior_history = prior_lib.train_prior(prior_config, obs, latents, prior_key)
        summary.update(prior_config=prior_config, prior_history=_history(prior_history))
        ckpt.save_params(
            out / "prior_params",
            prior_params,
            what=PRIOR_WHAT,
            metadata={"prior_config": dataclasses.asdict(prior_config)},
        )
    summary["seconds"] = time.perf_counter() - start
    write_json_atomic(out / SUMMARY_NAME, summary)
    return summary


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = tyro.cli(
            LatentSkillsCommand,
            args=argv,
            prog="python -m experiments.latent_skills",
            description=__doc__,
        )
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    command = "python -m experiments.latent_skills " + shlex.join(argv)
    try:
        summary = run(args, command)
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"interrupted: {args.out} is incomplete ({SUMMARY_NAME} is written last, only by "
            "a finished run); run the command again to train from the start.",
            file=sys.stderr,
        )
        return 130
    error_m = summary["heldout_reconstruction_error_m"]
    print(
        f"{args.kind}: held-out reconstruction error {error_m:.4f} m over "
        f"{summary['heldout_trajectories']} trajectories; wrote {args.out} in "
        f"{summary['seconds']:.0f} s"
    )
    if "prior_history" in summary:
        nll = min(summary["prior_history"]["eval/nll"])
        print(f"skill prior: held-out NLL {nll:.3f} nats (the best row's parameters are kept)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
