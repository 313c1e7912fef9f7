"""Saving and loading the trajectory VAE (experiments.latent_skills' atomic orbax files)."""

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
