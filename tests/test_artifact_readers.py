"""A corrupt artifact is refused by its reader with the file's path and what was expected,
never with a bare library error (issue 21): a truncated predictor, a broken ARX model, the
shared readers of :mod:`mixedplatoon.core.artifacts` and the stages that read through them."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mixedplatoon.core.artifacts import ArtifactError, open_npz, read_csv, read_json
from mixedplatoon.core.contract import trace_columns
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.sim.human import PredictiveStdGrid
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.studies.closed_loop_tables import read_run


@pytest.mark.parametrize("content", [b"PK\x03\x04 truncated", b"", b"not a zip file"])
def test_a_truncated_predictor_is_named(tmp_path, content):
    path = tmp_path / "sparse.npz"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=rf"^{path}: not a readable exported GP predictor"):
        GPPredictor.from_npz(path)


@pytest.mark.parametrize("content", ['{"dt": 0.25, "c": [1, 2', '{"dt": 0.25}', "[]", ""])
def test_a_broken_arx_model_is_named(tmp_path, content):
    path = tmp_path / "arx.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=rf"^{path}: not a readable ARX model"):
        ArxModel.read(path)


# --- the shared readers (mixedplatoon.core.artifacts) and the stages that use them ---------------

def _read_json(path):
    return read_json(path, "record", "the closed loop", ["a", "b"])


def _read_csv(path):
    return read_csv(path, "record", "the closed loop", ["a", "c"])


@pytest.mark.parametrize(("reader", "name", "content", "why"), [
    (_read_json, "run.json", "", "JSONDecodeError"),
    (_read_json, "run.json", '{"a": 1', "JSONDecodeError"),
    (_read_json, "run.json", "[1, 2]", "a JSON list"),
    (_read_json, "run.json", '{"a": 1}', "missing keys ['b']"),
    (_read_json, "absent.json", None, "FileNotFoundError"),
    (_read_csv, "rows.csv", "", "EmptyDataError"),
    (_read_csv, "rows.csv", "a,b\n1,2\n", "missing columns ['c']"),
    (_read_csv, "rows.csv", 'a,b,c\n1,"2\n', "ParserError"),
])
def test_the_shared_readers_name_the_file_and_the_writer(tmp_path, reader, name, content, why):
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    with pytest.raises(ArtifactError) as refused:
        reader(path)
    message = str(refused.value)
    assert message.startswith(f"{path}: not a readable record (") and why in message
    assert message.endswith("; rerun the closed loop")


def test_open_npz_refuses_a_single_array_and_a_missing_one(tmp_path):
    single, archive = tmp_path / "one.npy", tmp_path / "two.npz"
    np.save(single, np.zeros(3))
    np.savez(archive, low=np.zeros(2))
    with (pytest.raises(ArtifactError, match=r"one array, not an \.npz archive"),
          open_npz(single, "grid", "prepare")):
        pass
    with (pytest.raises(ArtifactError, match=r"missing arrays \['step'\]"),
          open_npz(archive, "grid", "prepare", ["low", "step"])):
        pass
    with open_npz(archive, "grid", "prepare", ["low"]) as data:
        assert data["low"].shape == (2,)


def test_a_truncated_human_std_grid_is_named(tmp_path):
    path = tmp_path / "human.npz"
    path.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ArtifactError, match=rf"^{path}: not a readable predictive std grid"):
        PredictiveStdGrid.from_npz(path)


def test_a_broken_closed_loop_record_is_named(tmp_path):
    scenario = Scenario.from_config("s", {"n_av": 1, "duration_s": 1.0,
                                          "reference_mps": [[0.0, 20.0]],
                                          "initial_gaps_m": 20.0, "initial_velocities_mps": 20.0})
    pd.DataFrame(columns=trace_columns(1)).to_csv(tmp_path / "gpmpc.csv", index=False)
    (tmp_path / "gpmpc.json").write_text('{"timing": ')
    with pytest.raises(ArtifactError, match=rf"^{tmp_path / 'gpmpc.json'}: not a readable "
                                            "closed-loop run record"):
        read_run(tmp_path, scenario, "gpmpc")
