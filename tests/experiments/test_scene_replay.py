"""Scene replay (``PipelineConfig.replay_scenes``): the scenes the SAC replay stores render back
to exactly the observations the environment returned, at resets and episode ends included, and
the pipeline stores scenes for the BEV by default."""

import jax
import jax.numpy as jnp
import numpy as np

import envs
from asap_jax.skill_env import SkillEnv
from experiments.presets import preset
from experiments.stages import scene_replay


def test_stored_scenes_render_the_observations_the_env_returned():
    smoke = preset("smoke")
    cfg = smoke.replace(
        env=smoke.env.replace(observation="bev", bev=envs.BEVConfig(size_px=16)),
        sac=smoke.sac,
    )
    assert cfg.stores_scenes and not smoke.stores_scenes
    assert not cfg.replace(replay_scenes=False).stores_scenes
    env, params = cfg.make_env()
    train_env = envs.AutoResetWrapper(SkillEnv(env, skill="paper", horizon=10))
    compact = scene_replay(env, params, train_env)

    def rollout(key):
        obs, state = train_env.reset(key, params)

        def body(carry, k):
            obs, state = carry
            action = jax.random.uniform(k, (train_env.action_size,), minval=-1.0, maxval=1.0)
            new_obs, new_state, _, terminated, truncated, info = train_env.step(
                k, state, action, params
            )
            final_ok = jnp.all(compact.render_fn(info["scene"]) == info["final_observation"])
            obs_ok = jnp.all(compact.render_fn(compact.scene_fn(new_state)) == new_obs)
            return (new_obs, new_state), (final_ok, obs_ok, terminated | truncated)

        start_ok = jnp.all(compact.render_fn(compact.scene_fn(state)) == obs)
        _, out = jax.lax.scan(body, (obs, state), jax.random.split(key, 30))
        return start_ok, *out

    start_ok, final_ok, obs_ok, done = jax.jit(jax.vmap(rollout))(
        jax.random.split(jax.random.PRNGKey(0), 4)
    )
    assert np.all(start_ok) and np.all(final_ok) and np.all(obs_ok)
    assert np.any(done)  # episodes ended, so resets were checked too
