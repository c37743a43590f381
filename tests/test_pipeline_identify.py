"""End to end: the identify stage on a small synthetic dataset made here.

Three driving scenarios x two drivers; each HV velocity is a known transfer function's response
(``mixedplatoon.models.identify.tf_response``) to that log's AV 2 velocity plus small seeded noise.
The stage runs through its command-line entry point with the ``consistent`` variant's parameters,
read from workflow/config.yaml.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest

from conftest import ROOT, synthetic_log
from mixedplatoon.core.config import load_config, stage_params
from mixedplatoon.core.provenance import verify_manifests
from mixedplatoon.data.logs import COLUMNS, DatasetDescription, write_description, write_log
from mixedplatoon.models.arx import TransferFunction, discretise
from mixedplatoon.models.identify import main, tf_response

TRUTH = TransferFunction(K=1.02, Tz=4.0, Tw=3.5, gamma=0.7, Td=0.5)
DT_LOG_S = 0.1
DURATION_S = 120.0
TRAIN = ["1_A", "2_B", "3_A"]
TEST = ["1_B", "2_A", "3_B"]
TF_KEYS = {"K", "Tz", "Tw", "gamma", "Td", "source", "fit_rmse", "reference_fit_rmse"}



def consistent_params() -> dict:
    return stage_params(load_config(ROOT / "workflow" / "config.yaml"), "consistent", "identify")


def _av2_velocity(scenario: int, driver: int, t: np.ndarray) -> np.ndarray:
    """Constant, chirp, constant; each scenario its own profile, each drive a little different."""
    rng = np.random.default_rng(100 * scenario + driver)
    level = 14.0 + 3.0 * scenario
    start, stop = 15.0, 95.0
    freq = 0.01 + 0.08 * np.clip(t - start, 0.0, None) / (stop - start)
    phase = 2 * np.pi * np.cumsum(freq) * (t[1] - t[0])
    chirp = (t >= start) & (t < stop)
    u = level + np.where(chirp, (5.0 + 0.5 * driver) * np.sin(phase), 0.0) + 1.5 * (t >= stop)
    return u + 0.05 * rng.standard_normal(len(t))


def write_synthetic_dataset(folder):
    folder.mkdir(parents=True, exist_ok=True)
    t = DT_LOG_S * np.arange(round(DURATION_S / DT_LOG_S) + 1)
    noise = np.random.default_rng(7)
    for scenario in (1, 2, 3):
        for driver, name in enumerate("AB"):
            v_av2 = _av2_velocity(scenario, driver, t)
            v_hv = tf_response(TRUTH, t, v_av2) + 0.05 * noise.standard_normal(len(t))
            write_log(synthetic_log(f"{scenario}_{name}", v_av2, v_hv, DT_LOG_S),
                      folder / f"{scenario}_{name}.csv")
    write_description(DatasetDescription("synthetic", tuple(TRAIN), tuple(TEST)), folder)
    return folder


def _run(dataset, out_dir, fig_dir, params):
    return main(["--dataset", str(dataset), "--params", json.dumps(params),
                 "--out-dir", str(out_dir), "--fig-dir", str(fig_dir)])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "synthetic")


@pytest.fixture(scope="module")
def stage(dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    out_dir, fig_dir = root / "consistent" / "identify", root / "consistent" / "figures"
    code = _run(dataset, out_dir, fig_dir, consistent_params())
    return code, out_dir, fig_dir


def test_identify_succeeds_and_writes_the_contract_files(stage):
    code, out_dir, fig_dir = stage
    assert code == 0
    for name in ("tf.json", "arx.json", "arx_rmse.csv", "manifest.json"):
        assert (out_dir / name).is_file(), name
    for stem in ("identify_profiles", "identify_arx_test_logs"):
        for ext in ("png", "pdf"):
            assert (fig_dir / f"{stem}.{ext}").stat().st_size > 0
    assert not [p for p in out_dir.iterdir() if p.name.startswith(".")]  # no temp files


def test_tf_json(stage):
    _, out_dir, _ = stage
    tf = json.loads((out_dir / "tf.json").read_text())
    assert set(tf) == TF_KEYS
    assert tf["source"] == "fitted"
    for key in TF_KEYS - {"source"}:
        assert isinstance(tf[key], float), key
    fitted = TransferFunction.from_mapping(tf)
    np.testing.assert_allclose(fitted.as_array(), TRUTH.as_array(), rtol=0.05)
    assert tf["fit_rmse"] < 0.1  # the mean of two drivers' 0.05 m/s noise, plus resampling
    assert tf["fit_rmse"] < tf["reference_fit_rmse"]  # the authors' values are not the truth here


def test_arx_json_is_the_fitted_tf_at_0_25_s(stage):
    _, out_dir, _ = stage
    arx = json.loads((out_dir / "arx.json").read_text())
    assert set(arx) == {"dt", "c", "b"}
    assert arx["dt"] == 0.25
    assert len(arx["c"]) == 4 and len(arx["b"]) == 4
    fitted = TransferFunction.from_mapping(json.loads((out_dir / "tf.json").read_text()))
    expected = discretise(fitted, 0.25)
    np.testing.assert_allclose(arx["c"], expected.c, rtol=1e-12)
    np.testing.assert_allclose(arx["b"], expected.b, rtol=1e-12)
    # and close to the truth's ARX (static gain K)
    assert sum(arx["b"]) / (1 + sum(arx["c"])) == pytest.approx(TRUTH.K, rel=0.05)


def test_arx_rmse_csv(stage):
    _, out_dir, _ = stage
    table = pd.read_csv(out_dir / "arx_rmse.csv")
    assert list(table.columns) == ["dataset", "rmse"]
    assert list(table["dataset"]) == TEST + ["mean"]
    assert np.isfinite(table["rmse"]).all() and (table["rmse"] > 0).all()
    assert table["rmse"].iloc[-1] == pytest.approx(table["rmse"].iloc[:-1].mean(), abs=2e-6)


def test_manifest_verifies(stage, dataset):
    _, out_dir, _ = stage
    manifest = json.loads((out_dir / "manifest.json").read_text())
    assert manifest["stage"] == "identify"
    assert manifest["params"] == consistent_params()
    assert sorted(manifest["inputs"]) == sorted(
        [str(dataset / "dataset.json")] + [str(dataset / f"{i}.csv") for i in sorted(TRAIN + TEST)])
    assert str(out_dir / "tf.json") in manifest["outputs"]
    assert verify_manifests(out_dir) == []


def test_reference_variant_uses_the_authors_values(dataset, tmp_path):
    params = consistent_params() | {"tf_source": "reference", "model_dt_s": 0.1}
    assert _run(dataset, tmp_path / "identify", tmp_path / "figures", params) == 0
    tf = json.loads((tmp_path / "identify" / "tf.json").read_text())
    assert tf["source"] == "reference"
    assert [tf[k] for k in ("K", "Tz", "Tw", "gamma", "Td")] == [1.0, 6.96, 4.76, 0.65, 0.512]
    assert tf["fit_rmse"] == pytest.approx(tf["reference_fit_rmse"], rel=1e-12)
    arx = json.loads((tmp_path / "identify" / "arx.json").read_text())
    assert arx["dt"] == 0.1
    np.testing.assert_allclose(arx["c"], [-3.0227, 3.3543, -1.6329, 0.3014], atol=6e-5)


def test_a_bad_csv_fails_the_stage_and_leaves_no_outputs(dataset, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken)
    frame = pd.read_csv(broken / "2_A.csv", dtype=str)
    frame.loc[41, "v_hv"] = "n/a km/h"  # data row 42
    frame.to_csv(broken / "2_A.csv", index=False)
    out_dir, fig_dir = tmp_path / "identify", tmp_path / "figures"
    code = _run(broken, out_dir, fig_dir, consistent_params())
    assert code != 0
    err = capsys.readouterr().err
    assert "2_A.csv" in err and "row 42" in err and "'v_hv'" in err
    for name in ("tf.json", "arx.json", "arx_rmse.csv", "manifest.json"):
        assert not (out_dir / name).exists(), name
    assert not fig_dir.exists() or not list(fig_dir.iterdir())


def test_a_missing_column_fails_the_stage(dataset, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken)
    frame = pd.read_csv(broken / "1_A.csv")
    frame.drop(columns=["v_av2"]).to_csv(broken / "1_A.csv", index=False)
    out_dir = tmp_path / "identify"
    assert _run(broken, out_dir, tmp_path / "figures", consistent_params()) != 0
    assert "missing column(s) ['v_av2']" in capsys.readouterr().err
    assert not (out_dir / "tf.json").exists()
    assert set(COLUMNS) - set(pd.read_csv(broken / "1_A.csv").columns) == {"v_av2"}
