"""Latent-skill baselines TaEc-RL (Zhou et al. 2022) and SPiRL (Pertsch et al. 2020).

Both learn motion skills as the latent z ∈ R^5 of a trajectory VAE and run RL over z:

- :mod:`~asap_jax.latent.data`: T-step ego-frame trajectory datasets (TaEc-RL's task-agnostic
  bicycle rollouts, SPiRL's demonstration windows with their scene indices).
- :mod:`~asap_jax.latent.vae`: the VAE (MLP encoder, GRU-over-bicycle decoder conditioned on
  the start speed), its loss and a jitted trainer with a held-out reconstruction error in m.
- :mod:`~asap_jax.latent.prior`: the action ↔ latent map (z = arctanh(a)), SPiRL's skill prior
  p(z|s) as an ``agents.networks.Actor`` for SAC's ``prior_kl``, and the closed-form Gaussian KL.
- :mod:`~asap_jax.latent.env`: ``LatentSkillEnv``, the skill-space environment over decoded z.
"""

from asap_jax.latent.data import (
    DemoWindows,
    TaskAgnosticConfig,
    TrajectoryData,
    demo_windows,
    sample_task_agnostic,
    sample_trajectory,
)
from asap_jax.latent.env import LatentSkillEnv, make_latent_skill_env
from asap_jax.latent.prior import (
    MAX_LATENT,
    PriorConfig,
    action_to_latent,
    gaussian_kl,
    latent_targets,
    latent_to_action,
    prior_nll,
    train_prior,
)
from asap_jax.latent.vae import (
    LATENT_DIM,
    VAEConfig,
    VAEParams,
    VAETrainConfig,
    decode,
    encode,
    init_vae,
    reconstruct,
    reconstruction_error_m,
    train_vae,
    vae_loss,
)

__all__ = [
    "LATENT_DIM",
    "MAX_LATENT",
    "DemoWindows",
    "LatentSkillEnv",
    "PriorConfig",
    "TaskAgnosticConfig",
    "TrajectoryData",
    "VAEConfig",
    "VAEParams",
    "VAETrainConfig",
    "action_to_latent",
    "decode",
    "demo_windows",
    "encode",
    "gaussian_kl",
    "init_vae",
    "latent_targets",
    "latent_to_action",
    "make_latent_skill_env",
    "prior_nll",
    "reconstruct",
    "reconstruction_error_m",
    "sample_task_agnostic",
    "sample_trajectory",
    "train_prior",
    "train_vae",
    "vae_loss",
]
