"""The driver-log CSV schema: every kind of bad file is refused with its own, precise message."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pandas as pd
import pytest

from conftest import synthetic_log
from mixedplatoon.data.logs import (
    COLUMNS,
    DESCRIPTION_NAME,
    DatasetDescription,
    LogValidationError,
    SampleLimits,
    read_dataset,
    read_description,
    read_log,
    resample,
    scenario_of,
    validate_frame,
    write_description,
    write_log,
)

N_ROWS = 30


def _good_log(log_id="1_RZ", seed=0):
    rng = np.random.default_rng(seed)
    t = 0.1 * np.arange(N_ROWS)
    v_av2 = 15.0 + 2.0 * np.sin(0.3 * t) + 0.05 * rng.standard_normal(N_ROWS)
    v_hv = 14.0 + 2.0 * np.sin(0.3 * (t - 0.5)) + 0.05 * rng.standard_normal(N_ROWS)
    return synthetic_log(log_id, v_av2, v_hv)


def _frame(log):
    """The log as a DataFrame of objects, so a test can put any text into a cell."""
    return pd.DataFrame({c: log[c] for c in COLUMNS}).astype(object)


def _write_frame(frame, path):
    frame.to_csv(path, index=False)
    return path


def _refusal(path) -> str:
    with pytest.raises(LogValidationError) as info:
        read_log(path)
    return str(info.value)


# --- good files ------------------------------------------------------------------------------

def test_write_read_round_trip_is_exact(tmp_path):
    log = _good_log()
    path = tmp_path / "1_RZ.csv"
    write_log(log, path)
    assert list(pd.read_csv(path).columns) == list(COLUMNS)
    back = read_log(path)
    assert back.log_id == "1_RZ"
    assert back.scenario == "1"
    assert len(back) == N_ROWS
    for name in COLUMNS:
        assert back[name].dtype == np.float64
        np.testing.assert_array_equal(back[name], log[name])


def test_extra_columns_and_any_column_order_are_accepted(tmp_path):
    frame = _frame(_good_log())
    frame["comment"] = "x"
    frame = frame[list(reversed(frame.columns))]
    log = read_log(_write_frame(frame, tmp_path / "2_YN.csv"))
    np.testing.assert_allclose(log["v_hv"], _good_log()["v_hv"], rtol=0, atol=1e-12)


def test_scenario_of():
    assert scenario_of("1_RZ") == "1"
    assert scenario_of("12_driver_7") == "12"
    for bad in ("1RZ", "_RZ", "1_", ""):
        with pytest.raises(LogValidationError, match="expected '<scenario>_<driver>'"):
            scenario_of(bad)


# --- each kind of bad CSV, its own message ---------------------------------------------------

def test_missing_column_is_named(tmp_path):
    frame = _frame(_good_log()).drop(columns=["v_av2", "aux"])
    path = _write_frame(frame, tmp_path / "1_RZ.csv")
    message = _refusal(path)
    assert str(path) in message
    assert "missing column" in message
    assert "'v_av2'" in message and "'aux'" in message
    assert "'v_hv'" in message  # the expected column list is spelled out
    assert "expected columns" in message


def test_non_numeric_cell_names_row_column_and_value(tmp_path):
    frame = _frame(_good_log())
    frame.loc[4, "v_hv"] = "12,5 m/s"  # data row 5
    path = _write_frame(frame, tmp_path / "1_RZ.csv")
    message = _refusal(path)
    assert str(path) in message
    assert "row 5," in message
    assert "column 'v_hv'" in message
    assert "12,5 m/s" in message
    assert "is not a number" in message


@pytest.mark.parametrize("cell", ["", "NaN"], ids=["empty", "nan"])
def test_nan_or_empty_cell_is_refused(tmp_path, cell):
    frame = _frame(_good_log())
    frame.loc[9, "p_av2"] = cell  # data row 10
    path = _write_frame(frame, tmp_path / "1_RZ.csv")
    message = _refusal(path)
    assert str(path) in message
    assert "row 10," in message
    assert "column 'p_av2'" in message
    assert "NaN, empty or infinite" in message
    assert "expected a finite number" in message


@pytest.mark.parametrize("cell", ["inf", "-inf"])
def test_infinite_cell_is_refused(tmp_path, cell):
    frame = _frame(_good_log())
    frame.loc[2, "a_hv"] = cell  # data row 3
    path = _write_frame(frame, tmp_path / "3_YN.csv")
    message = _refusal(path)
    assert str(path) in message
    assert "row 3," in message
    assert "column 'a_hv'" in message
    assert "inf" in message
    assert "expected a finite number" in message


@pytest.mark.parametrize("bad_time", [0.6, 0.5], ids=["repeated", "decreasing"])
def test_non_increasing_time_is_refused(tmp_path, bad_time):
    frame = _frame(_good_log())
    frame.loc[6, "t_s"] = 0.6  # data row 7
    frame.loc[7, "t_s"] = bad_time  # data row 8
    path = _write_frame(frame, tmp_path / "1_RZ.csv")
    message = _refusal(path)
    assert str(path) in message
    assert "row 8," in message
    assert "column 't_s'" in message
    assert f"time {bad_time} s does not increase" in message
    assert "previous row 0.6" in message
    assert "expected strictly increasing time" in message


@pytest.mark.parametrize("column,value", [("v_hv", 80.0), ("v_av1", -5.0), ("v_av2", 130.0)])
def test_velocity_out_of_range_is_refused(tmp_path, column, value):
    frame = _frame(_good_log())
    frame.loc[11, column] = value  # data row 12
    path = _write_frame(frame, tmp_path / "2_ZH.csv")
    message = _refusal(path)
    assert str(path) in message
    assert "row 12," in message
    assert f"column {column!r}" in message
    assert f"velocity {value} m/s" in message
    assert "outside the plausible range [-1.0, 70.0] m/s" in message


@pytest.mark.parametrize("stem", ["1RZ", "_RZ", "1_"])
def test_bad_log_id_in_file_name_is_refused(tmp_path, stem):
    path = tmp_path / f"{stem}.csv"
    write_log(_good_log(), path)
    message = _refusal(path)
    assert repr(stem) in message
    assert "expected '<scenario>_<driver>', e.g. '1_RZ'" in message


@pytest.mark.parametrize("where", ["csv-name", "dataset.json"])
def test_bad_log_id_message_names_the_file(tmp_path, where):
    if where == "csv-name":
        path = tmp_path / "1RZ.csv"
        write_log(_good_log(), path)
        message = _refusal(path)
    else:
        folder = _dataset(tmp_path)
        path = folder / DESCRIPTION_NAME
        _write_description(folder, {"name": "toy", "train": ["1A"], "test": ["2_A"]})
        with pytest.raises(LogValidationError) as info:
            read_description(folder)
        message = str(info.value)
    assert "'1A'" in message or "'1RZ'" in message
    assert str(path) in message


def test_empty_file_is_refused(tmp_path):
    path = tmp_path / "1_RZ.csv"
    path.write_bytes(b"")
    message = _refusal(path)
    assert str(path) in message
    assert "not a readable CSV" in message


def test_binary_file_is_refused(tmp_path):
    path = tmp_path / "1_RZ.csv"
    path.write_bytes(bytes(range(128, 256)) * 8)
    message = _refusal(path)
    assert str(path) in message
    assert "not a readable CSV" in message


def test_ragged_file_is_refused(tmp_path):
    path = tmp_path / "1_RZ.csv"
    header = ",".join(COLUMNS)
    row = ",".join(["1"] * len(COLUMNS))
    path.write_text(f"{header}\n{row}\n{row},1,2\n")
    message = _refusal(path)
    assert str(path) in message
    assert "not a readable CSV" in message


def test_header_only_file_is_refused(tmp_path):
    path = tmp_path / "1_RZ.csv"
    path.write_text(",".join(COLUMNS) + "\n")
    message = _refusal(path)
    assert str(path) in message
    assert "0 row(s); expected at least 2" in message


def test_missing_file_is_refused(tmp_path):
    path = tmp_path / "1_RZ.csv"
    message = _refusal(path)
    assert str(path) in message
    assert "driver log not found" in message


def test_messages_differ_between_kinds(tmp_path):
    """Each kind of bad file gets its own message, not one generic refusal."""
    frames = {}
    base = _frame(_good_log())
    frames["missing"] = base.drop(columns=["p_hv"])
    frames["text"] = base.copy()
    frames["text"].loc[3, "v_hv"] = "abc"
    frames["nan"] = base.copy()
    frames["nan"].loc[3, "v_hv"] = ""
    frames["time"] = base.copy()
    frames["time"].loc[3, "t_s"] = 0.0
    frames["range"] = base.copy()
    frames["range"].loc[3, "v_hv"] = 99.0
    kinds = {}
    for kind, frame in frames.items():
        message = _refusal(_write_frame(frame, tmp_path / "1_RZ.csv"))
        kinds[kind] = re.sub(r"\d+(\.\d+)?", "#", message.replace(str(tmp_path), ""))
    assert len(set(kinds.values())) == len(kinds), kinds


def test_validate_frame_names_its_source():
    frame = _frame(_good_log())
    frame.loc[0, "v_av1"] = "x"
    with pytest.raises(LogValidationError, match=r"^G1\.mat:logdata1_RZ: row 1, column 'v_av1'"):
        validate_frame(frame, "G1.mat:logdata1_RZ")


# --- the dataset description -----------------------------------------------------------------

def _dataset(tmp_path, ids=("1_A", "1_B", "2_A")):
    for i, log_id in enumerate(ids):
        write_log(_good_log(log_id, seed=i), tmp_path / f"{log_id}.csv")
    return tmp_path


def _write_description(folder, obj):
    (folder / DESCRIPTION_NAME).write_text(json.dumps(obj))


def test_description_round_trip(tmp_path):
    folder = _dataset(tmp_path)
    write_description(DatasetDescription("toy", ("1_A", "1_B"), ("2_A",)), folder)
    description = read_description(folder)
    assert description == DatasetDescription("toy", ("1_A", "1_B"), ("2_A",))
    assert description.logs == ("1_A", "1_B", "2_A")
    described, logs = read_dataset(folder)
    assert described == description
    assert sorted(logs) == ["1_A", "1_B", "2_A"]
    np.testing.assert_array_equal(logs["2_A"]["v_hv"], _good_log("2_A", seed=2)["v_hv"])


def test_description_not_found(tmp_path):
    folder = _dataset(tmp_path)
    with pytest.raises(LogValidationError) as info:
        read_description(folder)
    message = str(info.value)
    assert str(folder / DESCRIPTION_NAME) in message
    assert "not found" in message
    assert "'name', 'train'" in message and "'test'" in message


@pytest.mark.parametrize("key", ["name", "train", "test"])
def test_description_missing_key(tmp_path, key):
    folder = _dataset(tmp_path)
    obj = {"name": "toy", "train": ["1_A"], "test": ["2_A"]}
    del obj[key]
    _write_description(folder, obj)
    with pytest.raises(LogValidationError) as info:
        read_description(folder)
    message = str(info.value)
    assert str(folder / DESCRIPTION_NAME) in message
    assert f"missing key {key!r}" in message


@pytest.mark.parametrize("role", ["train", "test"])
def test_description_naming_a_missing_log(tmp_path, role):
    folder = _dataset(tmp_path)
    obj = {"name": "toy", "train": ["1_A"], "test": ["2_A"]}
    obj[role] = obj[role] + ["3_Z"]
    _write_description(folder, obj)
    with pytest.raises(LogValidationError) as info:
        read_description(folder)
    message = str(info.value)
    assert str(folder / DESCRIPTION_NAME) in message
    assert f"{role} log '3_Z' has no file 3_Z.csv" in message


@pytest.mark.parametrize("value", [[], "1_A"], ids=["empty", "not-a-list"])
def test_description_train_must_be_a_non_empty_list(tmp_path, value):
    folder = _dataset(tmp_path)
    _write_description(folder, {"name": "toy", "train": value, "test": ["2_A"]})
    with pytest.raises(LogValidationError, match="key 'train' must be a non-empty list of log ids"):
        read_description(folder)


def test_description_invalid_json(tmp_path):
    folder = _dataset(tmp_path)
    (folder / DESCRIPTION_NAME).write_text('{"name": "toy", "train": [')
    with pytest.raises(LogValidationError, match="not valid JSON"):
        read_description(folder)


def test_description_bad_log_id(tmp_path):
    folder = _dataset(tmp_path)
    _write_description(folder, {"name": "toy", "train": ["1A"], "test": ["2_A"]})
    with pytest.raises(LogValidationError, match="'1A': expected '<scenario>_<driver>'"):
        read_description(folder)


@pytest.mark.parametrize("text", [
    "null", "5", '{"name": "toy", "train": [1], "test": ["2_A"]}',
], ids=["null", "number", "non-string-id"])
def test_description_of_the_wrong_type_is_refused_cleanly(tmp_path, text):
    folder = _dataset(tmp_path)
    (folder / DESCRIPTION_NAME).write_text(text)
    with pytest.raises(LogValidationError, match=re.escape(str(folder / DESCRIPTION_NAME))):
        read_description(folder)


def test_read_dataset_refuses_a_bad_log_it_names(tmp_path):
    folder = _dataset(tmp_path)
    frame = _frame(_good_log("1_B"))
    frame.loc[5, "v_hv"] = "oops"
    _write_frame(frame, folder / "1_B.csv")
    _write_description(folder, {"name": "toy", "train": ["1_A", "1_B"], "test": ["2_A"]})
    with pytest.raises(LogValidationError, match=r"1_B\.csv: row 6, column 'v_hv'"):
        read_dataset(folder)


# --- resampling ------------------------------------------------------------------------------

def test_resample_onto_a_uniform_grid_from_the_log_start():
    rng = np.random.default_rng(7)
    t = 3.0 + np.cumsum(rng.uniform(0.09, 0.12, size=200))
    log = synthetic_log("1_RZ", 10.0 + 0.5 * t, 8.0 - 0.25 * t)
    log.columns["t_s"] = t  # irregular sampling, as in the real logs
    sampled = resample(log, 0.25)
    expected_n = int(np.floor((t[-1] - t[0]) / 0.25)) + 1
    assert len(sampled) == expected_n
    np.testing.assert_allclose(sampled["t_s"], 0.25 * np.arange(expected_n), atol=1e-12)
    grid = t[0] + sampled["t_s"]
    # linear signals are reproduced exactly by linear interpolation
    np.testing.assert_allclose(sampled["v_av2"], 10.0 + 0.5 * grid, atol=1e-9)
    np.testing.assert_allclose(sampled["v_hv"], 8.0 - 0.25 * grid, atol=1e-9)
    assert sampled.log_id == "1_RZ"
    assert set(sampled.columns) == set(COLUMNS)


def test_resample_at_the_log_step_is_the_identity():
    log = _good_log()
    sampled = resample(log, 0.1)
    assert len(sampled) == len(log)
    np.testing.assert_allclose(sampled["v_hv"], log["v_hv"], atol=1e-12)


# --- plausibility: units, gaps, repeated and padded column names (issue 21) ---------------

def test_time_in_milliseconds_is_refused(tmp_path):
    frame = _frame(_good_log())
    frame["t_s"] = 1000.0 * frame["t_s"].astype(float)
    message = _refusal(_write_frame(frame, tmp_path / "1_RZ.csv"))
    assert "median sample interval 100 s; expected at most 1 s" in message
    assert "milliseconds" in message


def test_a_pause_in_the_log_is_refused_with_its_row(tmp_path):
    frame = _frame(_good_log())
    t = frame["t_s"].astype(float).to_numpy().copy()
    t[20:] += 60.0                                     # a 60-s pause before data row 21
    frame["t_s"] = t
    message = _refusal(_write_frame(frame, tmp_path / "1_RZ.csv"))
    assert "row 21, column 't_s': a gap of 60.1 s" in message
    assert "expected at most 5" in message


def test_the_dataset_json_sample_limits_decide_what_a_reader_accepts(tmp_path):
    frame = _frame(_good_log())
    t = frame["t_s"].astype(float).to_numpy().copy()
    t[20:] += 1.0                                      # an 11-median pause before data row 21
    frame["t_s"] = t
    _write_frame(frame, tmp_path / "1_RZ.csv")
    write_log(_good_log("2_RZ", seed=1), tmp_path / "2_RZ.csv")
    description = DatasetDescription("mine", ("1_RZ",), ("2_RZ",))
    write_description(description, tmp_path)
    with pytest.raises(LogValidationError, match=r"1_RZ.csv: row 21, column 't_s'.*at most 5"):
        read_dataset(tmp_path)
    wider = dataclasses.replace(description, sample_limits=SampleLimits(max_gap_samples=12))
    write_description(wider, tmp_path)
    assert read_description(tmp_path) == wider
    _, logs = read_dataset(tmp_path)
    assert np.array_equal(logs["1_RZ"]["t_s"], t)


@pytest.mark.parametrize("limits, refusal", [
    ({"max_gap_samples": 0.5}, "'sample_limits.max_gap_samples' is 0.5; expected a number of "
                               "at least 1"),
    ({"max_median_ms": 1.0}, "'sample_limits' has unknown key 'max_median_ms'; expected "
                             "['max_gap_samples', 'max_median_s']"),
    ({"max_median_s": "1"}, "'sample_limits.max_median_s' is '1'; expected a number above 0"),
])
def test_a_bad_sample_limit_in_dataset_json_is_refused_by_name(tmp_path, limits, refusal):
    write_log(_good_log(), tmp_path / "1_RZ.csv")
    (tmp_path / DESCRIPTION_NAME).write_text(json.dumps(
        {"name": "mine", "train": ["1_RZ"], "test": ["1_RZ"], "sample_limits": limits}))
    with pytest.raises(LogValidationError) as refused:
        read_description(tmp_path)
    assert str(refused.value) == f"{tmp_path / DESCRIPTION_NAME}: {refusal}"


def test_a_repeated_column_is_refused(tmp_path):
    path = _write_frame(_frame(_good_log()), tmp_path / "1_RZ.csv")
    lines = path.read_text().splitlines()
    values = [line.split(",")[COLUMNS.index("v_hv")] for line in lines[1:]]
    path.write_text("\n".join([lines[0] + ",v_hv"]
                              + [f"{line},{v}" for line, v in zip(lines[1:], values)]) + "\n")
    assert "column(s) ['v_hv'] appear more than once" in _refusal(path)


def test_a_header_with_spaces_after_the_commas_is_read(tmp_path):
    log = _good_log()
    path = _write_frame(_frame(log), tmp_path / "1_RZ.csv")
    lines = path.read_text().splitlines()
    path.write_text("\n".join([", ".join(lines[0].split(",")), *lines[1:]]) + "\n")
    read = read_log(path)
    assert np.array_equal(read["v_hv"], log["v_hv"])


def test_a_missing_column_message_shows_what_was_found(tmp_path):
    frame = _frame(_good_log()).rename(columns={"v_hv": "v_human"})
    message = _refusal(_write_frame(frame, tmp_path / "1_RZ.csv"))
    assert "missing column(s) ['v_hv']" in message and "'v_human'" in message
