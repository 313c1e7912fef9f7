"""LatentSkillEnv: decoded VAE skills executed through follow_pose, under jit and vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from asap_jax import skills
from asap_jax.latent import env as env_lib
from asap_jax.latent import prior as prior_lib
from asap_jax.latent import vae

SMALL = dict(num_blocks=1, max_vehicles=40, traffic_density=0.05)
BATCH = 3


def _steering_vae(config):
    """An untrained VAE whose controls lean left and speed up, so skills visibly curve."""
    params = vae.init_vae(config, jax.random.PRNGKey(0))
    decoder = jax.tree.map(lambda x: x, params.decoder)
    decoder["params"]["control"]["bias"] = jnp.array([0.3, 0.8])
    return params.replace(decoder=decoder)


@pytest.fixture(scope="module")
def setup():
    env, params = envs.make("highway", **SMALL)
    vae_params = _steering_vae(vae.VAEConfig.for_env(env.config))
    senv = env_lib.LatentSkillEnv(env, vae_params)
    keys = jax.random.split(jax.random.PRNGKey(1), BATCH)
    obs, state = jax.jit(jax.vmap(senv.reset, in_axes=(0, None)))(keys, params)
    # Start moving (the ego spawns at rest) at 3, 6 and 9 m/s.
    ego = state.ego.replace(speed=jnp.array([3.0, 6.0, 9.0]))
    state = state.replace(ego=ego)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (BATCH, 5), minval=-0.9, maxval=0.9)
    step = jax.jit(jax.vmap(senv.step, in_axes=(0, 0, 0, None)))
    out = step(jax.random.split(jax.random.PRNGKey(3), BATCH), state, actions, params)
    return senv, vae_params, obs, state, actions, out


def test_latent_env_has_the_vae_action_space(setup):
    senv, vae_params, *_ = setup
    assert senv.action_size == vae_params.config.latent_dim == 5
    assert senv.skill == "latent" and senv.horizon == vae_params.config.horizon


def test_vmapped_jitted_step_returns_finite_rewards_and_advances_t_steps(setup):
    senv, _, obs, _, _, out = setup
    obs2, state2, reward, terminated, truncated, info = out
    assert reward.shape == terminated.shape == truncated.shape == (BATCH,)
    assert np.all(np.isfinite(np.asarray(reward)))
    assert obs2.shape == obs.shape and np.all(np.isfinite(np.asarray(obs2)))
    np.testing.assert_array_equal(np.asarray(state2.step), senv.horizon)
    np.testing.assert_array_equal(np.asarray(info["sim_steps"]), senv.horizon)
    assert info["trajectory"].shape == (BATCH, senv.horizon, 2)


def test_the_ego_follows_the_decoded_trajectory(setup):
    senv, vae_params, _, state, actions, out = setup
    info = out[-1]
    for b in range(BATCH):
        ego = jax.tree.map(lambda x, b=b: x[b], state.ego)
        z = prior_lib.action_to_latent(actions[b])
        np.testing.assert_allclose(np.asarray(info["theta"][b]), np.asarray(z), atol=1e-5)
        local = vae.decode(vae_params, z, ego.speed)
        world = np.asarray(skills.to_world(local, jnp.stack([ego.x, ego.y]), ego.heading))
        executed = np.asarray(info["executed"][b])
        np.testing.assert_allclose(np.asarray(info["trajectory"][b]), world[:, :2], atol=1e-4)
        np.testing.assert_allclose(executed[:, :2], world[:, :2], atol=1e-3)
        # follow_pose's heading and speed from the displacement are the decoded ones.
        np.testing.assert_allclose(executed[:, 2], world[:, 2], atol=1e-3)
        np.testing.assert_allclose(executed[:, 3], world[:, 3], atol=1e-3)
        moved = np.hypot(executed[-1, 0] - float(ego.x), executed[-1, 1] - float(ego.y))
        assert moved > 0.25 * float(ego.speed) * senv.horizon * senv.config.dt
        assert executed[-1, 2] - float(ego.heading) > 0.02  # the decoder steers left


def test_step_checks_the_action_shape_and_the_vae_kinematics(setup):
    senv, vae_params, _, state, *_ = setup
    one = jax.tree.map(lambda x: x[0], state)
    with pytest.raises(ValueError, match=r"SkillEnv\('latent'\)\.step.*\(5,\)"):
        senv.step(jax.random.PRNGKey(0), one, jnp.zeros(4), senv.default_params)
    env, _ = envs.make("highway", **SMALL)
    other = vae.init_vae(vae.VAEConfig.for_env(env.config, dt=0.05), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="dt"):
        env_lib.LatentSkillEnv(env, other)
    with pytest.raises(TypeError, match="vae_params"):
        env_lib.LatentSkillEnv(env, vae_params.decoder)
