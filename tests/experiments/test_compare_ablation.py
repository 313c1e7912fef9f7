"""The skill-length ablation on the smoke budget: each skill length builds its own priors.

Apart from `test_compare.py` so that a parallel test run (pytest-xdist, one file per worker)
trains these beside the suite fixture there.
"""

import pytest

from experiments import compare, suites
from tests.experiments.test_compare import tiny_budget


# The extremes of the ablation: T = 1 (a skill per simulation step) and T = 20; T = 5 takes the
# same code path as T = 10, which the suite fixture runs.
@pytest.mark.parametrize("horizon", [1, 20])
def test_skill_length_ablation_runs_with_its_own_priors(tmp_path, horizon):
    method = suites.METHODS[f"asap_rl_t{horizon}"]
    payload = compare.run_suite(
        "skill_length",
        tiny_budget(),
        tmp_path,
        methods=[method],
        progress=False,
        log=lambda _: None,
        compiler_options=compare.FAST_COMPILE,
    )
    result = payload["methods"][method.name]
    assert result["horizon"] == horizon
    assert result["sim_steps_per_seed"] == suites.budget("smoke").sim_steps_per_chunk
    assert (tmp_path / f"priors-T{horizon}" / "critic_params").is_dir()
