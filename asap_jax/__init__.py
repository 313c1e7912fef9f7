"""asap-jax: ASAP-RL (parameterized motion skills with expert priors) in pure JAX.

Importing the package registers the project's Gymnasium ids (``envs.gym_ids``):
``asap_jax/Highway-v0``, ``asap_jax/HighwayBEV-v0`` and the skill-space
``asap_jax/HighwaySkill-v0`` (paper skills, T = 10; built by ``asap_jax.skill_env.make_skill_env``).
"""

from envs import gym_ids as _gym_ids

SKILL_GYM_ID = "asap_jax/HighwaySkill-v0"

_gym_ids.register_env(SKILL_GYM_ID, "asap_jax.skill_env:make_skill_env", skill="paper", horizon=10)
