"""Scoring conventions (mixedplatoon.models.scoring): which samples score a model and train the
GP."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import synthetic_log
from mixedplatoon.data.logs import DriverLog, resample
from mixedplatoon.models.arx import TransferFunction, discretise, free_run
from mixedplatoon.models.scoring import scored_log

MODEL = discretise(TransferFunction(K=1.0, Tz=6.96, Tw=4.76, gamma=0.65, Td=0.512), 0.1)


def jittered_log(n: int = 60, seed: int = 0) -> DriverLog:
    """A log sampled at about 10 Hz with jitter (0.09 - 0.12 s), like the simulator's."""
    rng = np.random.default_rng(seed)
    log = synthetic_log("1_XX", 10 + np.sin(np.arange(n) / 5.0), 9 + np.cos(np.arange(n) / 4.0))
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.09, 0.12, n - 1))])
    return DriverLog(log.log_id, {**{c: log[c] for c in log.columns}, "t_s": t})


def test_pipeline_scoring_is_the_resampled_free_run_on_every_sample():
    log = jittered_log()
    s = scored_log(MODEL, log, "pipeline")
    sampled = resample(log, MODEL.dt_s)
    np.testing.assert_array_equal(s.k, np.arange(len(sampled["t_s"])))
    np.testing.assert_array_equal(s.arx_mps, free_run(MODEL, sampled["v_av2"]))
    np.testing.assert_array_equal(s.v_hv_mps, sampled["v_hv"])
    inputs, targets = s.residuals()               # training data: k >= 1 only
    assert len(targets) == len(s.k) - 1
    np.testing.assert_array_equal(inputs[0], [sampled["v_hv"][0], sampled["v_av2"][0]])


def test_published_scoring_uses_the_logs_own_samples_k_1_to_n_minus_2():
    log = jittered_log()
    n = len(log["t_s"])
    s = scored_log(MODEL, log, "published")
    np.testing.assert_array_equal(s.k, np.arange(1, n - 1))
    np.testing.assert_array_equal(s.t_s, log["t_s"][1:-1])            # not resampled
    held = free_run(MODEL, log["v_av2"], held_outputs=4)
    np.testing.assert_array_equal(s.arx_mps, held[1:-1])
    assert np.all(s.arx_mps[:3] == 0.0)                               # ARX outputs 1..3 held
    np.testing.assert_array_equal(s.inputs[0], [log["v_hv"][0], log["v_av2"][0]])
    _, targets = s.residuals()
    assert len(targets) == n - 2
    np.testing.assert_array_equal(targets, log["v_hv"][1:-1] - held[1:-1])


def test_unknown_scoring_and_short_logs_are_refused():
    with pytest.raises(ValueError, match="scoring 'matlab'"):
        scored_log(MODEL, jittered_log(), "matlab")
    with pytest.raises(ValueError, match="1_XX: 4 samples"):
        scored_log(MODEL, jittered_log(n=4), "published")
