"""Stage ingest: placing G1.mat (sha256 verified, atomic) and converting it to CSV logs."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import scipy.io

from conftest import G1_SHA256
from mixedplatoon.core.provenance import sha256_of, verify_manifests
from mixedplatoon.data import ingest
from mixedplatoon.data.ingest import IngestError, convert, fetch, logs_from_mat
from mixedplatoon.data.logs import COLUMNS, LogValidationError, read_dataset

G1_IDS = ["1_RZ", "1_YN", "1_ZH", "2_RZ", "2_YN", "2_ZH", "3_RZ", "3_YN", "3_ZH"]
TRAIN = ["1_YN", "1_ZH", "2_ZH", "2_RZ", "3_ZH", "3_RZ"]
TEST = ["1_RZ", "2_YN", "3_YN"]


def _assert_how_to_supply(message):
    assert f"sha256 {G1_SHA256}" in message
    assert "snakemake --config raw_mat=" in message


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir())


# --- fetch -----------------------------------------------------------------------------------

def test_fetch_refuses_a_wrong_checksum_and_leaves_nothing(tmp_path):
    source = tmp_path / "src" / "G1.mat"
    source.parent.mkdir()
    source.write_bytes(b"not the authors' file")
    out_dir = tmp_path / "raw"
    out_dir.mkdir()
    out = out_dir / "G1.mat"
    with pytest.raises(IngestError) as info:
        fetch(out, G1_SHA256, source, None)
    message = str(info.value)
    _assert_how_to_supply(message)
    assert sha256_of(source) in message  # what it got, beside what it expected
    assert "does not match" in message
    assert not out.exists()
    assert _leftovers(out_dir) == []


def test_fetch_refuses_a_missing_file_and_leaves_nothing(tmp_path):
    out_dir = tmp_path / "raw"
    out_dir.mkdir()
    out = out_dir / "G1.mat"
    missing = tmp_path / "nowhere" / "G1.mat"
    with pytest.raises(IngestError) as info:
        fetch(out, G1_SHA256, missing, None)
    message = str(info.value)
    _assert_how_to_supply(message)
    assert str(missing) in message
    assert "not found" in message
    assert not out.exists()
    assert _leftovers(out_dir) == []


def test_fetch_keeps_a_previous_good_file_when_the_new_one_is_wrong(tmp_path):
    out = tmp_path / "G1.mat"
    out.write_bytes(b"previous")
    bad = tmp_path / "bad.mat"
    bad.write_bytes(b"bad")
    with pytest.raises(IngestError):
        fetch(out, G1_SHA256, bad, None)
    assert out.read_bytes() == b"previous"
    assert _leftovers(tmp_path) == ["G1.mat", "bad.mat"]


def test_fetch_with_neither_source_nor_url(tmp_path):
    out = tmp_path / "G1.mat"
    with pytest.raises(IngestError) as info:
        fetch(out, G1_SHA256, None, None)
    _assert_how_to_supply(str(info.value))
    assert not out.exists()
    assert _leftovers(tmp_path) == []


def test_fetch_from_an_unreachable_url(tmp_path):
    out = tmp_path / "G1.mat"
    url = (tmp_path / "absent.mat").as_uri()  # file:// URL: no network needed
    with pytest.raises(IngestError) as info:
        fetch(out, G1_SHA256, None, url)
    message = str(info.value)
    _assert_how_to_supply(message)
    assert url in message
    assert not out.exists()
    assert _leftovers(tmp_path) == []


def test_fetch_from_a_url_with_a_wrong_checksum(tmp_path):
    wrong = tmp_path / "wrong.mat"
    wrong.write_bytes(b"something else")
    out = tmp_path / "raw" / "G1.mat"
    with pytest.raises(IngestError, match="does not match"):
        fetch(out, G1_SHA256, None, wrong.as_uri())
    assert not out.exists()
    assert _leftovers(out.parent) == []


def test_fetch_main_reports_the_problem_and_fails(tmp_path, capsys):
    out = tmp_path / "G1.mat"
    code = ingest.main(["fetch", "--out", str(out), "--sha256", G1_SHA256,
                        "--source", str(tmp_path / "absent.mat")])
    assert code != 0
    err = capsys.readouterr().err
    assert "snakemake --config raw_mat=" in err and G1_SHA256 in err
    assert not out.exists()


def test_fetch_places_the_real_file(g1_mat, tmp_path):
    out = tmp_path / "raw" / "G1.mat"
    assert fetch(out, G1_SHA256, g1_mat, None) == out
    assert sha256_of(out) == G1_SHA256
    assert out.stat().st_size == 357_200
    assert _leftovers(out.parent) == ["G1.mat"]


# --- reading the MATLAB file -----------------------------------------------------------------

def _toy_array(n=20, seed=0):
    rng = np.random.default_rng(seed)
    array = np.zeros((n, len(COLUMNS)))
    array[:, 0] = 0.1 * np.arange(n)
    array[:, [1, 4, 7]] = rng.uniform(10.0, 20.0, size=(n, 3))
    return array


def test_logs_from_mat_reads_logdata_arrays_and_ignores_others(tmp_path):
    path = tmp_path / "toy.mat"
    scipy.io.savemat(path, {"logdata1_AB": _toy_array(seed=1), "logdata2_CD": _toy_array(seed=2),
                            "ans": np.ones((5, 1))})
    logs = logs_from_mat(path)
    assert [log.log_id for log in logs] == ["1_AB", "2_CD"]
    np.testing.assert_array_equal(logs[1]["v_hv"], _toy_array(seed=2)[:, 7])


def test_logs_from_mat_refuses_a_wrong_shape(tmp_path):
    path = tmp_path / "toy.mat"
    scipy.io.savemat(path, {"logdata1_AB": _toy_array()[:, :10]})
    with pytest.raises(IngestError, match=r"logdata1_AB has shape \(20, 10\); expected \(n, 11\)"):
        logs_from_mat(path)


def test_logs_from_mat_refuses_a_file_without_logs(tmp_path):
    path = tmp_path / "toy.mat"
    scipy.io.savemat(path, {"ans": np.ones((5, 1))})
    with pytest.raises(IngestError, match="no arrays named logdata<S>_<driver>"):
        logs_from_mat(path)


def test_logs_from_mat_refuses_a_file_that_is_not_matlab(tmp_path):
    path = tmp_path / "toy.mat"
    path.write_text("hello, not a MATLAB file\n" * 20)
    with pytest.raises(IngestError, match="not a readable MATLAB v5 file"):
        logs_from_mat(path)


def test_logs_from_mat_validates_the_values(tmp_path):
    path = tmp_path / "toy.mat"
    array = _toy_array()
    array[6, 7] = np.nan
    scipy.io.savemat(path, {"logdata3_EF": array})
    with pytest.raises(LogValidationError, match=r"logdata3_EF: row 7, column 'v_hv'"):
        logs_from_mat(path)


# --- convert ---------------------------------------------------------------------------------

def test_convert_refuses_unknown_log_ids_and_writes_nothing(tmp_path):
    path = tmp_path / "toy.mat"
    scipy.io.savemat(path, {"logdata1_AB": _toy_array()})
    out_dir = tmp_path / "out"
    with pytest.raises(IngestError, match=r"dataset logs \['9_ZZ'\] not in the file"):
        convert(path, out_dir, "toy", ["1_AB"], ["9_ZZ"])
    assert not out_dir.exists() or _leftovers(out_dir) == []


def test_convert_real_g1(g1_mat, tmp_path):
    out_dir = tmp_path / "g1"
    paths = convert(g1_mat, out_dir, "g1", TRAIN, TEST)
    csvs = sorted(p.name for p in out_dir.glob("*.csv"))
    assert csvs == [f"{i}.csv" for i in G1_IDS]
    assert (out_dir / "dataset.json") in paths
    assert json.loads((out_dir / "dataset.json").read_text()) == {
        "name": "g1", "train": TRAIN, "test": TEST,
        "sample_limits": {"max_median_s": 1.0, "max_gap_samples": 5.0}}
    assert not [p for p in out_dir.iterdir() if p.name.startswith(".")]  # no temp files

    raw = scipy.io.loadmat(g1_mat)
    for log_id in G1_IDS:
        frame = pd.read_csv(out_dir / f"{log_id}.csv")
        assert list(frame.columns) == list(COLUMNS), log_id
        scenario, driver = log_id.split("_")
        expected = raw[f"logdata{scenario}_{driver}"]
        assert frame.shape == expected.shape
        assert frame.shape[0] == (1796 if log_id == "2_ZH" else 1795)
        np.testing.assert_array_equal(frame.to_numpy(), expected)  # full precision

    description, logs = read_dataset(out_dir)
    assert description.train == tuple(TRAIN) and description.test == tuple(TEST)
    assert sorted(logs) == G1_IDS
    assert verify_manifests(out_dir) == []
    manifest = json.loads((out_dir / "manifest.json").read_text())
    assert manifest["stage"] == "ingest"
    assert manifest["inputs"] == {str(g1_mat): G1_SHA256}
    assert len(manifest["outputs"]) == 10
