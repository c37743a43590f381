"""Issue 23, item 3: the WLTC class 3b drive cycle as a scenario's lead reference. The pinned
table against the regulation's facts; its checksum; the scenario's reference against the
table; the pinned-profile reader's refusals; the closed loop on the cycle's first 120 s (the
smoke preset's segment); the Monte Carlo's per-scenario run counts."""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from mixedplatoon.data.profiles import file_sha256, read_profile
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.timing import GAUSSIAN_CONTROLLERS, run_controllers
from mixedplatoon.studies.mc_cells import check_config, configured_cells
from test_mpc import ARX, CONTROL, synthetic_gp

ROOT = Path(__file__).resolve().parents[1]
CONFIG = yaml.safe_load((ROOT / "workflow/config.yaml").read_text())
ENTRY = CONFIG["scenarios"]["wltc_class3"]
TABLE = ROOT / ENTRY["reference_profile"]["file"]
#: UN GTR No. 15, Annex 1, class 3b: per phase its last sample (s), top speed (km/h) and
#: distance (km).
PHASES = {"low": (589, 56.5, 3.095), "medium": (1022, 76.6, 4.756),
          "high": (1477, 97.4, 7.162), "extra_high": (1800, 131.3, 8.254)}


def profile_entry(path: Path, **changes) -> dict:
    """A reference_profile entry for ``path`` with its true sha256 (unless changed)."""
    return {"file": str(path), "sha256": file_sha256(path), "units": "km/h", **changes}


def scenario_entry(**changes) -> dict:
    """The config's wltc_class3 entry, its file made absolute (the tests' working directory
    may be any)."""
    profile = {**ENTRY["reference_profile"], "file": str(TABLE)}
    return {**copy.deepcopy(ENTRY), "reference_profile": profile, **changes}


def test_the_pinned_table_is_the_regulations_class_3b_cycle():
    table = pd.read_csv(TABLE, comment="#")
    assert list(table.columns) == ["t_s", "v_kmh", "phase"]
    np.testing.assert_array_equal(table["t_s"], np.arange(1801))      # 1800 s at 1 Hz
    assert table["v_kmh"].iloc[[0, -1]].tolist() == [0.0, 0.0]
    assert table["v_kmh"].max() == 131.3
    assert table["v_kmh"].sum() == pytest.approx(83758.6, abs=1e-6)   # the source's checksum
    assert np.trapezoid(table["v_kmh"] / 3.6) / 1000 == pytest.approx(23.266, abs=0.001)
    assert list(dict.fromkeys(table["phase"])) == list(PHASES)
    first = 0
    for phase, (last, top_kmh, km) in PHASES.items():
        rows = table[table["phase"] == phase]
        assert rows["t_s"].tolist() == list(range(first, last + 1)), phase
        assert rows["v_kmh"].max() == top_kmh, phase
        span = table["v_kmh"].iloc[max(first - 1, 0):last + 1] / 3.6   # from the last phase's end
        assert np.trapezoid(span) / 1000 == pytest.approx(km, abs=0.001), phase
        first = last + 1


def test_the_config_pins_the_tables_sha256():
    assert ENTRY["reference_profile"]["sha256"] == hashlib.sha256(TABLE.read_bytes()).hexdigest()
    assert ENTRY["reference_profile"]["units"] == "km/h"


def test_a_changed_table_is_refused_naming_the_file_and_the_scenario(tmp_path):
    changed = tmp_path / "wltc_class3.csv"
    changed.write_text(TABLE.read_text().replace("\n13,1.7,low\n", "\n13,1.8,low\n"))
    entry = scenario_entry(reference_profile={**ENTRY["reference_profile"],
                                              "file": str(changed)})
    with pytest.raises(ValueError, match="sha256") as err:
        Scenario.from_config("wltc_class3", entry)
    message = str(err.value)
    assert "scenario 'wltc_class3'" in message and str(changed) in message
    assert ENTRY["reference_profile"]["sha256"] in message and file_sha256(changed) in message


def test_the_scenarios_reference_is_the_table_linear_between_samples():
    sc = Scenario.from_config("wltc_class3", scenario_entry())
    assert sc.duration_s == 1800.0 and sc.reference_interpolation == "linear"
    assert (sc.p0_av_m, sc.p0_hv_m) == ((0.0, -24.0), -48.0)         # emergency_braking's
    assert sc.v0_av_mps == (0.0, 0.0) and sc.v0_hv_mps == 0.0          # at rest
    v_kmh = pd.read_csv(TABLE, comment="#")["v_kmh"].to_numpy()
    t = np.array([0.0, 12.0, 13.0, 13.25, 589.5, 1022.0, 1600.75, 1800.0, 1801.5])
    expected_kmh = [0.0, 0.2, 1.7, 0.75 * v_kmh[13] + 0.25 * v_kmh[14],
                    0.5 * (v_kmh[589] + v_kmh[590]), v_kmh[1022],
                    0.25 * v_kmh[1600] + 0.75 * v_kmh[1601], 0.0, 0.0]
    assert v_kmh[12:15].tolist() == [0.2, 1.7, 5.4]
    np.testing.assert_allclose(sc.reference(t), np.array(expected_kmh) / 3.6, rtol=0, atol=1e-12)
    assert sc.reference(np.arange(0, 1800, 0.25)).max() == pytest.approx(131.3 / 3.6, abs=1e-12)


def test_the_step_form_still_holds_each_value():
    steps = {k: v for k, v in scenario_entry().items() if k != "reference_profile"}
    sc = Scenario.from_config("steps", {**steps, "reference_mps": [[0.0, 2.0], [1.0, 4.0]]})
    assert sc.reference_interpolation == "step"
    np.testing.assert_array_equal(sc.reference(np.array([0.0, 0.5, 1.0, 2.0])), [2, 2, 4, 4])


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "profile.csv"
    path.write_text(text)
    return path


@pytest.mark.parametrize(("text", "changes", "message"), [
    ("t_s,v_kmh\n0,0\n1,5\n", {"units": "mph"}, "units: 'mph', expected one of"),
    ("t_s,v_kmh\n0,0\n1,5\n", {"units": "m/s"}, "no column \\['v_mps'\\]"),
    ("t_s,v_kmh\n0,0\n1,5\n1,6\n", {}, "data row 2: t_s = 1 after 1, expected increasing"),
    ("t_s,v_kmh\n0,0\n1,fast\n", {}, "data row 1: v_kmh = 'fast', expected a finite number"),
    ("t_s,v_kmh\n1,0\n2,5\n", {}, "t_s must start at 0"),
    ("t_s,v_kmh\n0,0\n1,-5\n", {}, "data row 1: v_kmh = -5, expected a speed >= 0"),
])
def test_a_bad_profile_is_refused_naming_the_file_and_row(tmp_path, text, changes, message):
    path = _write(tmp_path, text)
    with pytest.raises(ValueError, match=message) as err:
        read_profile(profile_entry(path, **changes), "scenario 'bad'")
    assert "scenario 'bad': reference_profile" in str(err.value)


def test_a_missing_file_and_a_too_long_duration_are_refused(tmp_path):
    with pytest.raises(ValueError, match="cannot be read"):
        read_profile({"file": str(tmp_path / "none.csv"), "sha256": "0" * 64, "units": "km/h"},
                     "scenario 'x'")
    path = _write(tmp_path, "t_s,v_mps\n0,0\n10,5\n")
    entry = scenario_entry(reference_profile=profile_entry(path, units="m/s"), duration_s=10.5)
    with pytest.raises(ValueError, match=r"duration_s = 10\.5 s is longer than its "
                                         r"reference_profile"):
        Scenario.from_config("x", entry)
    both = {**entry, "duration_s": 10.0, "reference_mps": [[0.0, 1.0]]}
    with pytest.raises(ValueError, match="exactly one of reference_mps"):
        Scenario.from_config("x", both)
    sc = Scenario.from_config("x", {**entry, "duration_s": 10.0})
    assert sc.reference(np.array([2.5])) == pytest.approx(1.25)         # m/s, not converted


def test_the_closed_loop_on_the_smoke_segment_has_no_failed_step():
    """The cycle's first 120 s (the smoke preset's override), the Gaussian controllers (the
    conformal one's tightening is the GP-MPC's with other numbers: tests/test_mpc_conformal.py),
    the test suite's ARX and synthetic GPs as plant and model: the platoon starts
    from rest, moves off with the cycle, keeps within the velocity bounds, and no step fails.
    (The lead does not track the cycle's stops here either: the simulated HV pushes the
    platoon, docs/scenarios.md.)"""
    smoke = CONFIG["presets"]["smoke"]["scenarios"]["wltc_class3"]
    entry = scenario_entry(**{k: v for k, v in smoke.items() if k != "timing_repeats"})
    sc = Scenario.from_config("wltc_class3", entry)
    assert sc.duration_s == 120.0
    runs = run_controllers(ARX, synthetic_gp("exact", n=150, seed=1),
                           synthetic_gp("sparse", n=150, seed=1),
                           {**CONTROL, "timing_repeats": 1}, sc)
    assert set(runs) == set(GAUSSIAN_CONTROLLERS)
    for name, (frame, meta) in runs.items():
        assert len(frame) == 480 and meta["summary"]["failed_steps"] == 0, name
        np.testing.assert_allclose(frame["v_ref"], sc.reference(frame["t"]), atol=1e-12)
        assert (frame.loc[frame["t"] <= 11.0, "v_ref"] == 0).all()   # the cycle's idle start
        assert (frame.loc[0, ["v_av1", "v_av2", "v_hv"]] == 0).all(), name
        assert (frame["v_av1"] > 0).mean() > 0.85, name
        assert frame[["v_av1", "v_av2"]].abs().max().max() <= CONTROL["v_max_mps"] + 1e-9


def test_a_scenarios_own_run_count_replaces_its_cells_role_counts():
    config = copy.deepcopy(CONFIG)
    cells = configured_cells(config)
    preset = config["monte_carlo"]["run_presets"]["default"]
    wltc = [c for c in cells if c.scenario == "wltc_class3"]
    assert wltc and {c.runs for c in wltc} == {preset["scenario_runs"]["wltc_class3"]}
    assert {c.runs for c in cells if c.scenario == "emergency_braking"} == {preset["scenarios"]}
    config["monte_carlo"]["run_presets"]["default"]["scenario_runs"] = {"stress_braking": 3}
    assert {c.runs for c in configured_cells(config) if c.scenario == "stress_braking"} == {3}
    config["monte_carlo"]["run_presets"]["default"]["scenario_runs"] = {"wltc_class": 3}
    with pytest.raises(ValueError, match=r"scenario_runs: 'wltc_class' is not in "
                                         r"monte_carlo\.scenarios"):
        check_config(config)
