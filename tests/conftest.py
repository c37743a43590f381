"""Shared fixtures: where the real driver logs are, and small synthetic logs made here."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from mixedplatoon.logs import COLUMNS, DriverLog

ROOT = Path(__file__).resolve().parents[1]
G1_SHA256 = "630db2e3f957435eee62c32b7dab35e97feb4faa3eb5f36b26904814da8fae96"


def _g1_candidates():
    if os.environ.get("MIXEDPLATOON_G1_MAT"):
        yield Path(os.environ["MIXEDPLATOON_G1_MAT"])
    yield ROOT.parent / "shared" / "data" / "G1.mat"


@pytest.fixture(scope="session")
def g1_mat() -> Path:
    """Path to the authors' G1.mat: $MIXEDPLATOON_G1_MAT or ../shared/data/G1.mat.

    Skipped when absent, except under CI (env CI set), where absence is a failure.
    """
    for path in _g1_candidates():
        if path.is_file():
            return path
    message = "G1.mat not found (set MIXEDPLATOON_G1_MAT or place ../shared/data/G1.mat)"
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


def synthetic_log(log_id: str, v_av2: np.ndarray, v_hv: np.ndarray, dt_s: float = 0.1) -> DriverLog:
    """A schema-complete log with the given AV 2 and HV velocities (other columns derived)."""
    n = len(v_av2)
    t = dt_s * np.arange(n)
    columns = {name: np.zeros(n) for name in COLUMNS}
    columns.update(t_s=t, v_av1=np.asarray(v_av2, float), v_av2=np.asarray(v_av2, float),
                   v_hv=np.asarray(v_hv, float))
    for vehicle, offset in (("av1", 60.0), ("av2", 40.0), ("hv", 0.0)):
        columns[f"a_{vehicle}"] = np.gradient(columns[f"v_{vehicle}"], t)
        columns[f"p_{vehicle}"] = offset + np.concatenate(
            [[0.0], np.cumsum(columns[f"v_{vehicle}"][:-1] * dt_s)])
    return DriverLog(log_id, columns)
