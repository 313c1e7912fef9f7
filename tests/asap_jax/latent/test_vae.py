"""The trajectory VAE: held-out reconstruction after a short training, feasibility of decoded
skills, start-speed conditioning, the loss and config validation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.latent import data as data_lib
from asap_jax.latent import vae
from envs.highway.config import HighwayConfig

VEHICLE = HighwayConfig()
MODEL = vae.VAEConfig.for_env(VEHICLE)
TRAIN = vae.VAETrainConfig(model=MODEL, num_steps=300, eval_every=100, batch_size=128)
DATA = data_lib.TaskAgnosticConfig(num_trajectories=2048, horizon=MODEL.horizon)
# Held-out mean position error (m) the short training must reach; untrained it is ~0.5 m and
# the full training (experiments.latent_skills, 3000 updates) reaches ~0.02 m.
HELD_OUT_ERROR_M = 0.2


@pytest.fixture(scope="module")
def trained():
    data = data_lib.sample_task_agnostic(jax.random.PRNGKey(0), VEHICLE, DATA)
    params, history = vae.train_vae(TRAIN, data, jax.random.PRNGKey(1))
    return params, jax.device_get(history)


@pytest.fixture(scope="module")
def fresh():
    """Trajectories no training run saw (another key)."""
    return data_lib.sample_task_agnostic(jax.random.PRNGKey(7), VEHICLE, DATA)


@pytest.fixture(scope="module")
def error_fn():
    return jax.jit(vae.reconstruction_error_m)


@pytest.fixture(scope="module")
def decode_many():
    return jax.jit(jax.vmap(vae.decode, in_axes=(None, 0, 0)))


def test_short_training_reconstructs_held_out_trajectories(trained, fresh, error_fn):
    params, history = trained
    held_out = history["eval/reconstruction_error_m"]
    assert held_out.shape == (TRAIN.num_evals,)
    np.testing.assert_array_equal(history["step"], [100, 200, 300])
    assert np.all(np.isfinite(history["train/loss"]))
    assert held_out[-1] < HELD_OUT_ERROR_M, held_out
    untrained = float(error_fn(vae.init_vae(MODEL, jax.random.PRNGKey(1)), fresh))
    on_fresh = float(error_fn(params, fresh))
    assert on_fresh < HELD_OUT_ERROR_M < untrained, (on_fresh, untrained)


@pytest.mark.parametrize("latent_std", [1.0, 3.0])
def test_decoded_skills_are_kinematically_feasible_for_random_latents(
    trained, decode_many, latent_std
):
    params, _ = trained
    z_key, v_key = jax.random.split(jax.random.PRNGKey(3))
    z = latent_std * jax.random.normal(z_key, (512, MODEL.latent_dim))
    v0 = jax.random.uniform(v_key, (512,), minval=0.0, maxval=MODEL.max_speed)
    traj = np.asarray(decode_many(params, z, v0))
    assert traj.shape == (512, MODEL.horizon, 4) and np.all(np.isfinite(traj))
    tol = 1e-4
    speeds = np.concatenate([np.asarray(v0)[:, None], traj[..., 3]], axis=1)
    assert np.all((speeds >= 0.0) & (speeds <= MODEL.max_speed + tol))
    assert np.all(np.abs(np.diff(speeds, axis=1)) <= MODEL.accel_gain * MODEL.dt + tol)
    # Curvature |Δψ / Δs| with Δs = v_{k-1} dt, the arc the bicycle's heading update turns
    # over: at most tan(min(g_δ, δ_max)) / L (0.169 1/m for the highway ego), 1e-4 slack.
    headings = np.concatenate([np.zeros((512, 1)), traj[..., 2]], axis=1)
    turn = np.abs(np.angle(np.exp(1j * np.diff(headings, axis=1))))
    arc = speeds[:, :-1] * MODEL.dt
    assert np.all(turn <= MODEL.max_curvature * arc + tol)
    # Every decoded position is reachable in one step (what follow_pose needs).
    xy = np.concatenate([np.zeros((512, 1, 2)), traj[..., :2]], axis=1)
    assert np.all(np.linalg.norm(np.diff(xy, axis=1), axis=-1) <= MODEL.max_speed * MODEL.dt + tol)
    assert math.isclose(MODEL.max_curvature, math.tan(0.4) / 2.5)


def test_decoder_starts_from_the_given_speed(trained, decode_many):
    params, _ = trained
    z = jnp.zeros((3, MODEL.latent_dim))
    v0 = jnp.array([0.0, 4.0, 9.0])
    traj = np.asarray(decode_many(params, z, v0))
    first = traj[:, 0, 3]
    assert np.all(np.abs(first - np.asarray(v0)) <= MODEL.accel_gain * MODEL.dt + 1e-5)
    # The same latent means a different path at another start speed: the distance scales.
    assert traj[2, -1, 0] > traj[1, -1, 0] + 2.0


def test_loss_is_reconstruction_plus_beta_kl(trained, fresh):
    params, _ = trained
    traj, v0 = fresh.traj[:64], fresh.start_speed[:64]
    loss_fn = jax.jit(vae.vae_loss, static_argnums=0)
    loss, metrics = loss_fn(TRAIN, params, traj, v0, jax.random.PRNGKey(0))
    expected = metrics["reconstruction_m2"] + TRAIN.beta * metrics["kl"]
    np.testing.assert_allclose(float(loss), float(expected), rtol=1e-5)
    assert float(metrics["kl"]) > 0.0
    assert 0.0 < float(metrics["position_error_m"]) < 2 * HELD_OUT_ERROR_M


def test_encoder_gives_a_latent_per_trajectory_and_checks_shapes(trained, fresh):
    params, _ = trained
    mu, log_std = vae.encode(params, fresh.traj[0])
    assert mu.shape == log_std.shape == (MODEL.latent_dim,)
    with pytest.raises(ValueError, match=r"\(10, 4\).*vmap"):
        vae.encode(params, fresh.traj[:2])
    with pytest.raises(ValueError, match=r"z must have shape \(5,\)"):
        vae.decode(params, jnp.zeros(4), 1.0)


def test_configs_name_the_bad_field():
    with pytest.raises(ValueError, match=r"VAEConfig\.horizon"):
        vae.VAEConfig(horizon=0)
    with pytest.raises(ValueError, match=r"VAEConfig\.max_speed"):
        vae.VAEConfig(max_speed=-1.0)
    with pytest.raises(ValueError, match=r"num_steps must be an integer multiple of eval_every"):
        vae.VAETrainConfig(num_steps=150, eval_every=100)
    with pytest.raises(ValueError, match="holdout_fraction"):
        vae.VAETrainConfig(holdout_fraction=1.0)
