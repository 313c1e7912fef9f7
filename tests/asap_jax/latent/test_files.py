"""Saving and loading latent skills: the VAE's atomic orbax files, the cached stage of the
comparison (reused only with the same settings) and the command line's errors."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.files import FileValidationError
from asap_jax.latent import vae
from experiments import latent_skills


def test_saved_vae_loads_back_with_its_config_and_decodes_the_same(tmp_path):
    config = vae.VAEConfig(horizon=6, hidden_dim=32)
    params = vae.init_vae(config, jax.random.PRNGKey(4))
    path = latent_skills.save_vae(tmp_path / "vae_params", params, {"kind": "taec"})
    loaded = latent_skills.load_vae(path)
    assert loaded.config == config
    z = jnp.linspace(-1.0, 1.0, config.latent_dim)
    np.testing.assert_array_equal(vae.decode(loaded, z, 3.0), vae.decode(params, z, 3.0))
    with pytest.raises(FileValidationError):
        latent_skills.load_vae(tmp_path / "missing")


TINY = latent_skills.LatentSkillsConfig(
    num_steps=2, batch_size=8, num_trajectories=16, prior_steps=2
)


@pytest.fixture(scope="module")
def smoke_env():
    import envs

    return envs.make(
        "highway", num_blocks=0, first_block_m=80.0, spawn_range_m=60.0, max_vehicles=16
    )


def test_the_latent_stage_trains_once_then_reuses_and_refuses_other_settings(tmp_path, smoke_env):
    env, params = smoke_env
    lines = []
    out = tmp_path / "latent-taec"
    first = latent_skills.latent_stage(
        out, "taec", TINY, env, params, jax.random.PRNGKey(0), log=lines.append
    )
    assert first.prior is None and (out / latent_skills.SUMMARY_NAME).is_file()
    again = latent_skills.latent_stage(
        out, "taec", TINY, env, params, jax.random.PRNGKey(9), log=lines.append
    )
    assert "cached" in lines[-1]
    z = jnp.full((5,), 0.3)
    np.testing.assert_array_equal(vae.decode(again.vae, z, 4.0), vae.decode(first.vae, z, 4.0))
    with pytest.raises(FileValidationError, match=r"other settings.*config"):
        latent_skills.latent_stage(
            out, "taec", dataclasses.replace(TINY, beta=0.5), env, params, jax.random.PRNGKey(0)
        )
    (out / latent_skills.SUMMARY_NAME).write_text("{not json")
    with pytest.raises(FileValidationError, match="not readable JSON"):
        latent_skills.latent_stage(out, "taec", TINY, env, params, jax.random.PRNGKey(0))


def test_spirl_needs_demonstrations_and_settings_are_checked(smoke_env):
    env, params = smoke_env
    with pytest.raises(ValueError, match="needs the demonstrations"):
        latent_skills.train_latent_skills("spirl", TINY, env, params, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"kind"):
        latent_skills.train_latent_skills("vae", TINY, env, params, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"LatentSkillsConfig\.prior_max_pairs"):
        latent_skills.LatentSkillsConfig(prior_max_pairs=1)
    with pytest.raises(ValueError, match=r"LatentSkillsConfig\.learning_rate"):
        latent_skills.LatentSkillsConfig(learning_rate=0.0)


def test_the_command_line_refuses_bad_settings_with_the_field_named(tmp_path, capsys):
    assert latent_skills.main(["--kind", "taec", "--out", str(tmp_path), "--num-steps", "0"]) == 2
    assert "LatentSkillsConfig.num_steps" in capsys.readouterr().err
    a_file = tmp_path / "f"
    a_file.write_text("")
    assert latent_skills.main(["--kind", "spirl", "--out", str(a_file)]) == 2
    assert "--out must be a folder" in capsys.readouterr().err


def test_a_diverged_training_is_refused_and_nothing_is_saved(tmp_path, smoke_env, monkeypatch):
    env, params = smoke_env
    real = vae.train_vae

    def diverged(config, data, key):
        params_, history = real(config, data, key)
        return params_, history | {"train/loss": jnp.full_like(history["train/loss"], jnp.nan)}

    monkeypatch.setattr(vae, "train_vae", diverged)
    out = tmp_path / "latent-taec"
    with pytest.raises(latent_skills.validation.NonFiniteLossError, match=r"train/loss=nan"):
        latent_skills.latent_stage(out, "taec", TINY, env, params, jax.random.PRNGKey(0))
    assert not out.exists()
