"""The sensitivity stage's findings on small hand-made tables (the stage's runs are covered
by the workflow test)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mixedplatoon.studies import sensitivity

TABLE = pd.DataFrame({
    "case": ["as configured", "as configured", "slower plant", "slower plant"],
    "controller": ["nominal", "gpmpc", "nominal", "gpmpc"],
    "final_p_av1": [100.0, 200.0, 110.0, 201.0], "final_p_av2": [90.0, 190.0, 90.0, 190.0],
    "final_p_hv": [80.0, 180.0, 80.0, 171.0]})


def test_position_change_measures_each_case_against_the_configured_run():
    np.testing.assert_allclose(sensitivity.position_change(TABLE), [0.0, 0.0, 0.10, 0.05])


def test_paper_distance_is_the_configured_run_s_largest_relative_difference():
    paper = {"nominal": {"final_p_av1": 95.0, "final_p_av2": 90.0, "final_p_hv": 80.0},
             "gpmpc": {"final_p_av1": 200.0}}  # not every final position: no distance
    assert sensitivity.paper_distance(TABLE, paper) == pytest.approx({"nominal": 5.0 / 95.0})
