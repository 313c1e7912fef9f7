"""asap-jax: ASAP-RL (parameterized motion skills with expert priors) in pure JAX.

Importing the package registers the project's Gymnasium ids (``envs.gym_ids``):
``asap_jax/Highway-v0``, ``asap_jax/HighwayBEV-v0``, the roundabout and intersection ids
(``asap_jax/Roundabout-v0``, ``asap_jax/IntersectionBEV-v0``, ...) and the skill-space
``asap_jax/HighwaySkill-v0``, ``asap_jax/RoundaboutSkill-v0`` and
``asap_jax/IntersectionSkill-v0`` (paper skills, T = 10; built by
``asap_jax.skill_env.make_skill_env``).
"""

from envs import gym_ids as _gym_ids

SKILL_GYM_ID = "asap_jax/HighwaySkill-v0"

SKILL_GYM_IDS = {
    SKILL_GYM_ID: "highway",
    "asap_jax/RoundaboutSkill-v0": "roundabout",
    "asap_jax/IntersectionSkill-v0": "intersection",
}

for _id, _name in SKILL_GYM_IDS.items():
    _gym_ids.register_env(
        _id, "asap_jax.skill_env:make_skill_env", skill="paper", horizon=10, name=_name
    )
