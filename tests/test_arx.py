"""Eq. (1) -> eq. (2): Pade + ZOH of the authors' transfer function, and the ARX free run."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import signal

from mixedplatoon.models.arx import (
    ARX_ORDER,
    ArxModel,
    TransferFunction,
    discretise,
    free_run,
    rmse,
    step,
)

#: The authors' identified transfer function (REFERENCE.md sec. 2).
AUTHORS_TF = TransferFunction(K=1.0, Tz=6.96, Tw=4.76, gamma=0.65, Td=0.512)

#: Published coefficients, 4 decimals (REFERENCE.md sec. 2).
PUBLISHED = {
    0.1: ((-3.0227, 3.3543, -1.6329, 0.3014), (0.0063, -0.0303, 0.0495, -0.0254)),
    0.25: ((-2.2379, 1.5795, -0.3895, 0.0499), (-0.0093, 0.0400, 0.0048, -0.0335)),
}
#: Half a unit of the 4th decimal, plus float slack.
ROUNDING = 0.5e-4 + 1e-9


@pytest.mark.parametrize("dt_s", [0.1, 0.25])
def test_authors_tf_gives_the_published_coefficients(dt_s):
    model = discretise(AUTHORS_TF, dt_s)
    c, b = PUBLISHED[dt_s]
    assert model.dt_s == dt_s
    assert len(model.c) == len(model.b) == ARX_ORDER
    np.testing.assert_allclose(model.c, c, rtol=0, atol=ROUNDING)
    np.testing.assert_allclose(model.b, b, rtol=0, atol=ROUNDING)


def _pade2(td):
    """Second-order Pade of exp(-td s), written out (independent of python-control)."""
    a = td**2 / 12.0
    return [a, -td / 2.0, 1.0], [a, td / 2.0, 1.0]


@pytest.mark.parametrize("tf,dt_s", [
    (AUTHORS_TF, 0.1),
    (TransferFunction(K=1.3, Tz=2.0, Tw=3.0, gamma=0.9, Td=0.8), 0.25),
])
def test_arx_step_response_equals_the_continuous_one_at_the_samples(tf, dt_s):
    """ZOH is exact for a step: the ARX step response is the continuous one sampled."""
    pade_num, pade_den = _pade2(tf.Td)
    num = np.polymul(pade_num, [tf.K * tf.Tz, tf.K])
    den = np.polymul(pade_den, [tf.Tw**2, 2 * tf.gamma * tf.Tw, 1.0])
    n = 400
    t = dt_s * np.arange(n)
    _, expected = signal.step((num, den), T=t)
    model = discretise(tf, dt_s)
    np.testing.assert_allclose(free_run(model, np.ones(n)), expected, rtol=0, atol=1e-8)


@pytest.mark.parametrize("K", [1.0, 0.8, 1.3])
def test_static_gain_is_K(K):
    model = discretise(TransferFunction(K, 4.8, 4.0, 0.65, 0.46), 0.25)
    assert sum(model.b) / (1.0 + sum(model.c)) == pytest.approx(K, rel=1e-9)


def test_zero_delay_is_discretised():
    tf = TransferFunction(1.0, 6.96, 4.76, 0.65, 0.0)
    model = discretise(tf, 0.25)
    assert len(model.c) == len(model.b) == ARX_ORDER
    _, expected = signal.step(([tf.Tz, 1.0], [tf.Tw**2, 2 * tf.gamma * tf.Tw, 1.0]),
                              T=0.25 * np.arange(200))
    np.testing.assert_allclose(free_run(model, np.ones(200)), expected, atol=1e-8)


def test_free_run_follows_the_paper_convention_from_zero_history():
    """v[k] = -sum c_i v[k-i] + sum b_i u[k-i], with v and u zero before sample 0."""
    model = ArxModel(0.1, (-0.5, 0.1, 0.02, -0.01), (0.3, 0.2, -0.1, 0.05))
    rng = np.random.default_rng(3)
    u = rng.normal(15.0, 2.0, size=50)
    v = np.zeros(50)
    for k in range(50):
        v[k] = sum(-model.c[i - 1] * v[k - i] + model.b[i - 1] * u[k - i]
                   for i in range(1, 5) if k - i >= 0)
    out = free_run(model, u)
    np.testing.assert_allclose(out, v, rtol=1e-12, atol=1e-12)
    assert out[0] == 0.0
    assert out[1] == pytest.approx(0.3 * u[0])


def test_step_agrees_with_free_run():
    model = discretise(AUTHORS_TF, 0.1)
    rng = np.random.default_rng(11)
    u = 20.0 + rng.normal(0.0, 1.0, size=60)
    v = free_run(model, u)
    for k in (4, 17, 59):
        v_hist = v[k - 4:k][::-1]
        u_hist = u[k - 4:k][::-1]
        assert step(model, v_hist, u_hist) == pytest.approx(v[k], rel=1e-10)


def test_rmse_is_eq_8():
    assert rmse(np.array([1.0, 2.0, 3.0, 4.0]), np.array([1.0, 0.0, 3.0, 6.0])) == pytest.approx(
        np.sqrt(8.0 / 4.0))
    assert rmse([2.0, 2.0], [2.0, 2.0]) == 0.0


def test_arx_json_round_trip(tmp_path):
    model = discretise(AUTHORS_TF, 0.25)
    obj = model.to_json()
    assert set(obj) == {"dt", "c", "b"}
    assert len(obj["c"]) == len(obj["b"]) == 4
    path = tmp_path / "arx.json"
    path.write_text(json.dumps(obj))
    assert ArxModel.read(path) == model


def test_arx_json_with_wrong_order_is_refused():
    with pytest.raises(ValueError, match="expected 4 c and b coefficients"):
        ArxModel.from_json({"dt": 0.1, "c": [1.0, 2.0, 3.0], "b": [1.0, 2.0, 3.0, 4.0]})


def test_transfer_function_conversions():
    tf = TransferFunction.from_mapping({"K": 1, "Tz": 6.96, "Tw": 4.76, "gamma": 0.65,
                                        "Td": 0.512, "extra": "ignored"})
    assert tf == AUTHORS_TF
    np.testing.assert_array_equal(tf.as_array(), [1.0, 6.96, 4.76, 0.65, 0.512])
    assert TransferFunction.from_array(tf.as_array()) == tf
    rational = tf.rational_part()
    np.testing.assert_allclose(np.ravel(rational.num[0][0]), [6.96, 1.0])
    np.testing.assert_allclose(np.ravel(rational.den[0][0]), [4.76**2, 2 * 0.65 * 4.76, 1.0])
