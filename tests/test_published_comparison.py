"""The pipeline's run beside a published run (mixedplatoon.studies.published_comparison)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import scipy.io

from mixedplatoon.core.contract import PUBLISHED_COMPARED
from mixedplatoon.core.provenance import sha256_of
from mixedplatoon.studies import published_comparison as pc

T = 0.25
K = 240


def pipeline_run(tmp_path, controller="nominal"):
    """A pipeline-shaped run of 2 AVs and one HV over 240 steps, written as simulate does."""
    t = T * np.arange(K + 1)
    v = np.column_stack([10 + np.sin(t / 5), 9 + np.cos(t / 7)])
    p = np.column_stack([np.zeros(K + 1), np.full(K + 1, -24.0)]) + np.cumsum(T * v, axis=0)
    v_hv = 8.0 + np.sin(t / 3)
    p_hv = -48.0 + np.cumsum(T * v_hv)
    frame = pd.DataFrame({"t": t[:K], "v_ref": 10.0, "p_av1": p[:K, 0], "v_av1": v[:K, 0],
                          "a_av1": 0.0, "p_av2": p[:K, 1], "v_av2": v[:K, 1], "a_av2": 0.0,
                          "p_hv": p_hv[:K], "v_hv": v_hv[:K]})
    summary = {"final_p_av1": p[K, 0], "final_p_av2": p[K, 1], "final_p_hv": p_hv[K],
               "min_gap_hv": float(np.min(p[:, 1] - p_hv)), "control_cost": 1234.5}
    meta = {"final_state": {"p_av": p[K].tolist(), "v_av": v[K].tolist(), "p_hv": p_hv[K]},
            "summary": summary, "loop_dt_s": T}
    frame.to_csv(tmp_path / f"{controller}.csv", index=False)
    (tmp_path / f"{controller}.json").write_text(json.dumps(meta))
    arrays = {"AV_positions": p, "AV_velocities": v, "AV_accelerations": np.zeros((K, 2)),
              "H_positions_gp": p_hv[:, None], "H_velocities_gp": v_hv[:K, None],
              "H_velocities": v_hv[:K, None], "mpc_cost": np.full((K, 1), 1234.5 / K),
              "v_reference": np.full((K + 1, 1), 10.0), "ET": np.full((K, 1), 0.2)}
    return frame, meta, arrays


def write_mat(path, arrays):
    scipy.io.savemat(path, arrays)
    return sha256_of(path)


def cli(tmp_path, mat, sha):
    return pc.main(["--run-dir", str(tmp_path), "--published", f"nominal={mat}",
                    "--sha256", f"nominal={sha}", "--params", json.dumps({"parting_mps": 0.1}),
                    "--gap-m", "20", "--out", str(tmp_path / "out.csv"),
                    "--fig-dir", str(tmp_path / "fig"), "--manifest-dir", str(tmp_path / "m")])


def test_identical_runs_compare_equal_and_a_shifted_one_parts_where_it_shifts(tmp_path):
    _, _, arrays = pipeline_run(tmp_path)
    sha = write_mat(tmp_path / "same.mat", arrays)
    assert cli(tmp_path, tmp_path / "same.mat", sha) == 0
    row = pd.read_csv(tmp_path / "out.csv").iloc[0]
    assert row["rms_v_hv_mps"] == pytest.approx(0.0, abs=1e-12)
    assert row["max_abs_p_av2_m"] == pytest.approx(0.0, abs=1e-9)
    assert row["first_parting_step"] == -1
    for name in PUBLISHED_COMPARED:
        assert row[name] == pytest.approx(row[f"published_{name}"], rel=1e-9), name
    assert (tmp_path / "fig/published_vs_pipeline_nominal.png").stat().st_size > 0
    moved = dict(arrays, AV_velocities=arrays["AV_velocities"].copy(),
                 H_velocities_gp=arrays["H_velocities_gp"] + 0.5)
    moved["AV_velocities"][100:, 1] += 0.2                     # AV 2 parts at step 100
    sha = write_mat(tmp_path / "moved.mat", moved)
    assert cli(tmp_path, tmp_path / "moved.mat", sha) == 0
    row = pd.read_csv(tmp_path / "out.csv").iloc[0]
    assert row["first_parting_step"] == 100 and row["first_parting_t_s"] == pytest.approx(25.0)
    assert row["rms_v_hv_mps"] == pytest.approx(0.5)


@pytest.mark.parametrize("doctor, message", [
    ("checksum", "sha256"), ("missing", "'mpc_cost' missing"), ("rows", "H_velocities_gp")])
def test_a_doctored_published_file_is_refused_and_nothing_is_written(tmp_path, doctor, message,
                                                                      capsys):
    _, _, arrays = pipeline_run(tmp_path)
    if doctor == "missing":
        arrays.pop("mpc_cost")
    if doctor == "rows":
        arrays["H_velocities_gp"] = arrays["H_velocities_gp"][:239]
    sha = write_mat(tmp_path / "run.mat", arrays)
    if doctor == "checksum":
        sha = "0" * 64
    assert cli(tmp_path, tmp_path / "run.mat", sha) == 2
    err = capsys.readouterr().err
    assert message in err and "run.mat" in err
    assert not (tmp_path / "out.csv").exists() and not (tmp_path / "m").exists()
