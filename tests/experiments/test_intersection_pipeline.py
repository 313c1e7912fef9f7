"""``python -m experiments.intersection`` end to end on the smoke preset, checked as the
roundabout's run in ``test_junction_pipeline`` (a module of its own: a test worker each)."""

import pytest

from tests.experiments.test_junction_pipeline import check_run, run_scenario


@pytest.mark.slow
def test_the_intersection_runs_every_stage_evaluates_and_resumes(tmp_path, capsys):
    run_scenario("intersection", tmp_path)
    check_run("intersection", tmp_path, capsys)
