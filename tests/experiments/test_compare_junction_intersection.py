"""The main suite on the smoke budget at the intersection (see ``test_compare_junction``)."""

import pytest

from tests.experiments.test_compare_junction import check_main_suite


@pytest.mark.slow
def test_the_main_suite_runs_on_the_intersection(tmp_path):
    check_main_suite("intersection", tmp_path)
