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
``load_latent_skills(out, env)`` reads them back (``load_vae(out / "vae_params")`` the VAE alone).

``experiments.compare`` trains the same skills as a cached stage of its main suite
(``latent_stage``), on its budget's environment and, for SPiRL, its shared expert
demonstrations.
"""

from __future__ import annotations

import dataclasses
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import envs
from asap_jax import checkpoint as ckpt
from asap_jax.demos import collect_rule_expert
from asap_jax.files import FileValidationError, config_diff, read_json
from asap_jax.io import to_jsonable, write_json_atomic
from asap_jax.latent import data as data_lib
from asap_jax.latent import prior as prior_lib
from asap_jax.latent import vae
from asap_jax.types import PyTree
from envs import validation

SUMMARY_NAME = "latent_skills.json"  # written last: its presence marks finished latent skills
VAE_WHAT = "trajectory VAE"
PRIOR_WHAT = "SPiRL skill prior"
LatentKind = Literal["taec", "spirl"]
LATENT_KINDS: tuple[str, ...] = ("taec", "spirl")
# The prior's network: (architecture, hidden sizes) of the SAC actor it regularises.
PriorNetwork = tuple[str, tuple[int, ...]]


@dataclasses.dataclass(frozen=True)
class LatentSkillsConfig:
    """How the latent skills are trained (static, hashable; part of a comparison's budget).

    Attributes:
        horizon: T, simulation steps per skill (the original: 10).
        num_steps: VAE updates.
        batch_size: VAE minibatch size.
        beta: weight of the VAE's KL term (m² per nat).
        learning_rate: VAE Adam step size.
        num_trajectories: task-agnostic trajectories (taec).
        control_hold_steps: steps each random control is held (taec).
        prior_steps: skill-prior updates (spirl).
        prior_max_pairs: the most (observation, z) pairs the prior is fit on (spirl); a random
            subset when there are more windows (a BEV observation is 200 kB), None for all.
    """

    horizon: int = 10
    num_steps: int = 3000
    batch_size: int = 256
    beta: float = 1e-3
    learning_rate: float = 2e-3
    num_trajectories: int = 8192
    control_hold_steps: int = 5
    prior_steps: int = 2000
    prior_max_pairs: int | None = None

    def __post_init__(self):
        owner = "LatentSkillsConfig"
        validation.check_int(owner, "num_trajectories", self.num_trajectories, lo=2)
        for name in ("horizon", "num_steps", "batch_size", "control_hold_steps", "prior_steps"):
            validation.check_int(owner, name, getattr(self, name), lo=1)
        validation.check_number(owner, "beta", self.beta, lo=0.0, unit="m² per nat")
        validation.check_number(owner, "learning_rate", self.learning_rate, lo=0.0, lo_open=True)
        if self.prior_max_pairs is not None:
            validation.check_int(owner, "prior_max_pairs", self.prior_max_pairs, lo=2)


@dataclasses.dataclass
class LatentSkills:
    """Trained latent skills.

    Attributes:
        kind: ``"taec"`` or ``"spirl"``.
        vae: the trajectory VAE (``LatentSkillEnv`` decodes with it).
        prior: for spirl, the skill prior p(z|s) (``agents.networks.Actor`` variables of
            ``prior_config``); None for taec.
        prior_config: the prior's network and training settings (spirl), else None.
        summary: what ``latent_skills.json`` holds (settings, histories, held-out errors).
    """

    kind: str
    vae: vae.VAEParams
    prior: PyTree | None
    prior_config: prior_lib.PriorConfig | None
    summary: dict[str, Any]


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


def _settings(
    kind: str, config: LatentSkillsConfig, model: vae.VAEConfig, prior: PriorNetwork
) -> dict[str, Any]:
    """What determines the trained skills (compared when cached skills are reused)."""
    return to_jsonable(
        {"kind": kind, "config": config, "vae_config": model, "prior_network": prior}
    )


def train_latent_skills(
    kind: str,
    config: LatentSkillsConfig,
    env: Any,
    env_params: Any,
    key: jax.Array,
    *,
    demos: Any = None,
    prior_network: PriorNetwork = ("mlp", (256, 256)),
    log: Callable[[str], None] = print,
) -> LatentSkills:
    """Train the VAE (and for spirl the skill prior) for the control-space scene ``env``.

    Args:
        kind: ``"taec"``: the VAE on task-agnostic bicycle rollouts (no simulator frames);
            ``"spirl"``: the VAE on the T-step windows of ``demos`` and the prior p(z|s) on
            (observation at the window's start, encoder mean of the window).
        config: the settings.
        env: the scene environment (its ego kinematics and dt shape the VAE; its observation
            is the prior's input).
        env_params: its parameters (observations of the demonstration scenes).
        key: PRNG key (data, VAE, prior).
        demos: ``asap_jax.demos.Demonstrations`` of ``env`` (spirl only).
        prior_network: the SAC actor's architecture and hidden sizes (spirl).
        log: progress lines.

    Raises:
        ValueError: an unknown kind, or spirl without demonstrations.
    """
    validation.check_choice("train_latent_skills", "kind", kind, LATENT_KINDS)
    if kind == "spirl" and demos is None:
        raise ValueError("train_latent_skills: kind 'spirl' needs the demonstrations (demos=).")
    start = time.perf_counter()
    data_key, vae_key, prior_key = jax.random.split(key, 3)
    model = vae.VAEConfig.for_env(env.config, horizon=config.horizon)
    train_config = vae.VAETrainConfig(
        model=model,
        beta=config.beta,
        learning_rate=config.learning_rate,
        batch_size=config.batch_size,
        num_steps=config.num_steps,
        eval_every=_eval_every(config.num_steps),
    )
    summary: dict[str, Any] = {
        "settings": _settings(kind, config, model, prior_network),
        "vae_train_config": to_jsonable(train_config),
    }
    if kind == "taec":
        sampler = data_lib.TaskAgnosticConfig(
            num_trajectories=config.num_trajectories,
            horizon=config.horizon,
            control_hold_steps=config.control_hold_steps,
        )
        data = data_lib.sample_task_agnostic(data_key, env.config, sampler)
        summary["data"] = {"source": "task_agnostic", "config": to_jsonable(sampler)}
        windows = None
    else:
        windows = data_lib.demo_windows(demos, config.horizon)
        data = windows.data
        summary["data"] = {
            "source": "demonstrations",
            "episodes": demos.num_episodes,
            "success_rate": float(np.mean(demos.success)),
            "windows": int(data.traj.shape[0]),
        }
    num = int(data.traj.shape[0])
    log(
        f"latent skills ({kind}): training the VAE on {num} trajectories "
        f"({config.num_steps} updates)"
    )
    vae_params, history = vae.train_vae(train_config, data, vae_key)
    history = _history(history)
    validation.check_finite_metrics(
        history,
        where=f"the {kind} trajectory VAE's training",
        hint="Lower --learning-rate or --beta; the parameters were not saved.",
    )
    summary.update(
        vae_history=history,
        heldout_trajectories=vae.holdout_size(num, train_config.holdout_fraction),
        heldout_reconstruction_error_m=history["eval/reconstruction_error_m"][-1],
    )
    prior_params = prior_config = None
    if windows is not None:
        pairs = np.arange(num)
        if config.prior_max_pairs is not None and num > config.prior_max_pairs:
            pick = jax.random.choice(
                jax.random.fold_in(prior_key, 1), num, (config.prior_max_pairs,), replace=False
            )
            pairs = np.sort(np.asarray(pick))
        scenes = jax.tree_util.tree_map(
            lambda x: jnp.asarray(x)[windows.episode[pairs], windows.index[pairs]], demos.scenes
        )
        obs = jax.jit(jax.vmap(env.observe, in_axes=(0, None)))(scenes, env_params)
        latents = prior_lib.latent_targets(vae_params, data_lib.take(data, pairs))
        prior_config = prior_lib.PriorConfig(
            latent_dim=model.latent_dim,
            architecture=prior_network[0],
            hidden_sizes=tuple(prior_network[1]),
            num_steps=config.prior_steps,
            eval_every=_eval_every(config.prior_steps),
        )
        log(
            f"latent skills ({kind}): training the skill prior on {len(pairs)} "
            "(observation, z) pairs"
        )
        prior_params, prior_history = prior_lib.train_prior(prior_config, obs, latents, prior_key)
        prior_history = _history(prior_history)
        # The prior keeps its best held-out row, so a diverged run would pass silently.
        validation.check_finite_metrics(
            prior_history,
            where="the SPiRL skill prior's training",
            hint="The parameters were not saved.",
        )
        summary.update(
            prior_config=to_jsonable(prior_config),
            prior_pairs=len(pairs),
            prior_history=prior_history,
        )
    summary["seconds"] = time.perf_counter() - start
    return LatentSkills(kind, vae_params, prior_params, prior_config, summary)


def save_latent_skills(out: str | Path, skills: LatentSkills, extra: dict | None = None) -> None:
    """Write ``vae_params/``, for spirl ``prior_params/``, then ``latent_skills.json`` (last,
    so that its presence marks a complete set); each atomically."""
    out = Path(out)
    save_vae(out / "vae_params", skills.vae, {"kind": skills.kind})
    if skills.prior is not None:
        ckpt.save_params(
            out / "prior_params",
            skills.prior,
            what=PRIOR_WHAT,
            metadata={"prior_config": dataclasses.asdict(skills.prior_config)},
        )
    write_json_atomic(out / SUMMARY_NAME, {"kind": skills.kind, **(extra or {}), **skills.summary})


def load_latent_skills(out: str | Path, env: Any) -> LatentSkills:
    """The latent skills ``save_latent_skills`` wrote to ``out``, checked file by file.

    Args:
        out: the folder.
        env: the scene environment the prior reads observations of (its shape and dtype
            build the prior's template).

    Raises:
        asap_jax.files.FileValidationError: a missing, unfinished or mismatching file.
    """
    out = Path(out)
    summary = read_json(out / SUMMARY_NAME, dict)
    kind = summary.get("kind")
    if kind not in LATENT_KINDS:
        raise FileValidationError(
            f"{out / SUMMARY_NAME} names latent skills of kind {kind!r}, not one of "
            f"{LATENT_KINDS}; delete {out} to train them again."
        )
    vae_params = load_vae(out / "vae_params")
    prior = prior_config = None
    if kind == "spirl":
        meta = ckpt.read_params_metadata(out / "prior_params", what=PRIOR_WHAT)["metadata"]
        fields = dict(meta["prior_config"])
        fields["hidden_sizes"] = tuple(fields["hidden_sizes"])
        prior_config = prior_lib.PriorConfig(**fields)
        dummy = jnp.zeros((1, *env.observation_shape), env.observation_dtype)
        template = prior_config.actor().init(jax.random.PRNGKey(0), dummy)
        prior = ckpt.load_params(out / "prior_params", template, what=PRIOR_WHAT)
    return LatentSkills(kind, vae_params, prior, prior_config, summary)


def latent_stage(
    out: str | Path,
    kind: str,
    config: LatentSkillsConfig,
    env: Any,
    env_params: Any,
    key: jax.Array,
    *,
    demos: Callable[[], Any] | None = None,
    prior_network: PriorNetwork = ("mlp", (256, 256)),
    log: Callable[[str], None] = print,
) -> LatentSkills:
    """The latent skills in ``out``: loaded when a finished set with the same settings is
    there, else trained (``train_latent_skills``) and saved (``save_latent_skills``).

    Args:
        demos: builds the demonstrations (spirl; called only when training is needed).
        Others as ``train_latent_skills``.

    Raises:
        asap_jax.files.FileValidationError: ``out`` holds latent skills trained with other
            settings (the differing settings are named), or a corrupt set.
    """
    out = Path(out)
    if (out / SUMMARY_NAME).exists():
        skills = load_latent_skills(out, env)
        model = vae.VAEConfig.for_env(env.config, horizon=config.horizon)
        wanted = _settings(kind, config, model, prior_network)
        diff = config_diff(skills.summary.get("settings") or {}, wanted, where=SUMMARY_NAME)
        if diff:
            raise FileValidationError(
                f"{out} holds latent skills trained with other settings ({'; '.join(diff)}); "
                "delete the folder to train them again."
            )
        log(
            f"latent skills ({kind}): cached in {out} (held-out reconstruction error "
            f"{skills.summary['heldout_reconstruction_error_m']:.4f} m)"
        )
        return skills
    skills = train_latent_skills(
        kind,
        config,
        env,
        env_params,
        key,
        demos=None if demos is None else demos(),
        prior_network=prior_network,
        log=log,
    )
    save_latent_skills(out, skills)
    log(
        f"latent skills ({kind}): held-out reconstruction error "
        f"{skills.summary['heldout_reconstruction_error_m']:.4f} m, saved in {out}"
    )
    return skills


@dataclasses.dataclass(frozen=True)
class LatentSkillsCommand:
    """Train the latent skills (trajectory VAE, and for SPiRL the skill prior).

    Attributes:
        kind: "taec" (task-agnostic trajectories) or "spirl" (demonstrations and a prior).
        out: output folder.
        seed: PRNG seed of data, training and splits.
        demo_episodes: rule-expert episodes (spirl).
        demo_max_steps: simulation steps per expert episode (spirl).
        prior_hidden_sizes: the prior's MLP widths: those of the SAC actor it will regularise.
        config: the training settings (``--horizon``, ``--num-steps``, ``--beta``, ...).
    """

    kind: LatentKind
    out: str
    seed: int = 0
    demo_episodes: int = 64
    demo_max_steps: int = 400
    prior_hidden_sizes: tuple[int, ...] = (256, 256)
    config: Annotated[LatentSkillsConfig, tyro.conf.arg(name="")] = LatentSkillsConfig()

    def __post_init__(self):
        owner = "LatentSkillsCommand"
        validation.check_choice(owner, "kind", self.kind, LATENT_KINDS)
        validation.check_int(owner, "seed", self.seed, lo=0, hi=2**31 - 1)
        for name in ("demo_episodes", "demo_max_steps"):
            validation.check_int(owner, name, getattr(self, name), lo=2)
        validation.check_int_tuple(owner, "prior_hidden_sizes", self.prior_hidden_sizes, lo=1)
        validation.check_type(owner, "config", self.config, LatentSkillsConfig)

    def check_out(self) -> None:
        """Refuse an ``out`` that is a file (checked by ``main``, before any work)."""
        out = Path(self.out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out must be a folder; {self.out!r} is a file.")


def run(args: LatentSkillsCommand, command: str) -> dict:
    """Train and save on the default highway; returns the summary in ``latent_skills.json``."""
    start = time.perf_counter()
    key = jax.random.PRNGKey(args.seed)
    env, env_params = envs.make("highway")
    demos = None
    if args.kind == "spirl":
        print(f"collecting {args.demo_episodes} rule-expert episodes ...", flush=True)
        demos = collect_rule_expert(
            env,
            env_params,
            jax.random.split(key, 3)[0],
            num_episodes=args.demo_episodes,
            horizon=args.config.horizon,
            max_steps=args.demo_max_steps,
        )
    skills = train_latent_skills(
        args.kind,
        args.config,
        env,
        env_params,
        key,
        demos=demos,
        prior_network=("mlp", tuple(args.prior_hidden_sizes)),
        log=lambda line: print(line, flush=True),
    )
    skills.summary["seconds"] = time.perf_counter() - start
    save_latent_skills(args.out, skills, {"command": command, "seed": args.seed})
    return skills.summary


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
    try:
        args.check_out()
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    command = "python -m experiments.latent_skills " + shlex.join(argv)
    try:
        summary = run(args, command)
    except validation.NonFiniteLossError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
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
