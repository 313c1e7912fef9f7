"""Agents: SAC (the ASAP-RL learner), PPO (control-space baseline), networks and replay."""

from asap_jax.agents.distribution import log_prob
from asap_jax.agents.ppo import PPO, PPOConfig, PPOState, compute_gae, make_ppo
from asap_jax.agents.replay import (
    ReplayBuffer,
    ReplayState,
    bytes_per_transition,
    make_replay_buffer,
)
from asap_jax.agents.sac import SAC, SACConfig, SACState, make_sac

__all__ = [
    "PPO",
    "SAC",
    "PPOConfig",
    "PPOState",
    "ReplayBuffer",
    "ReplayState",
    "SACConfig",
    "SACState",
    "bytes_per_transition",
    "compute_gae",
    "log_prob",
    "make_ppo",
    "make_replay_buffer",
    "make_sac",
]
