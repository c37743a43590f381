"""SUMO as the simulated human (issue 23): the SUMO plant, this project's IDM plant, the
cross-check, SUMO's start and its processes."""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mixedplatoon.models.car_following import IdmParameters
from mixedplatoon.sim.idm_human import IdmHuman, follow_ballistic
from mixedplatoon.sim.sumo_human import (
    SumoHuman,
    SumoSession,
    SumoStartError,
    follow_trajectory,
    idm_vtype,
    krauss_vtype,
    read_idm_parameters,
    run_seed,
    write_network,
)
from mixedplatoon.studies.mc_humans import make_human, sumo_record
from mixedplatoon.studies.sumo_check import cross_check

SRC = Path(__file__).resolve().parents[1] / "src"
FIXTURE = Path(__file__).parent / "data" / "car_following_fixture.json"
IDM = IdmParameters(v0_mps=30.0, time_headway_s=1.2, s0_m=2.0, a_max_mps2=1.5, b_comf_mps2=2.0,
                    delta=4.0)
DT = 0.25
ROAD = {"road_length_m": 5000.0, "speed_limit_mps": 50.0, "leader_length_m": 0.0,
        "emergency_decel_mps2": 9.0}

# By hand, IDM with the parameters above, HV at 16 m/s, leader at 15 m/s, net gap 25 m:
#   s* = 2 + 16 * 1.2 + 16 * 1 / (2 sqrt(1.5 * 2)) = 25.8188022
#   a  = 1.5 (1 - (16/30)^4 - (25.8188022/25)^2) = 1.5 (1 - 0.0809086 - 1.0665772) = -0.2212287
#   v1 = 16 + 0.25 a = 15.9446929;  ballistic x1 = x0 + 0.25 (16 + 15.9446928) / 2 = x0 + 3.9930866
# then (the loop's gap 25 + 0.25 (15 - 16) = 24.75 m):
#   s* = 2 + 15.9446929 * 1.2 + 15.9446929 * 0.9446929 / 3.4641016 = 25.4818985
#   a  = 1.5 (1 - 0.0797957 - 1.0600178) = -0.2097203;  v2 = 15.9446929 + 0.25 a = 15.8922629
HAND_V = (15.9446929, 15.8922629)
HAND_DX1 = 3.9930866


def os_children(pid: int | None = None) -> list[int]:
    """The live child processes of ``pid`` (default: this process), from /proc (Linux)."""
    pid = os.getpid() if pid is None else pid
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        found += [int(c) for c in task.read_text().split()]
    return sorted(found)


@pytest.fixture(scope="module")
def sumo_idm():
    human = SumoHuman("sumo_idm", idm_vtype(IDM, DT, 9.0), DT, 5000.0, 50.0)
    yield human
    SumoSession.close()


def test_project_idm_plant_against_hand_computed_values():
    plant = IdmHuman(IDM, DT).start(16.0, 15.0)
    assert plant.advance(15.0, 25.0) == pytest.approx(HAND_V[0], abs=1e-6)
    assert plant.advance(15.0, 24.75) == pytest.approx(HAND_V[1], abs=1e-6)
    # v = 1 m/s, leader stopped 1 m ahead: a = 1.5 (1 - (1/30)^4 - (3.4886751 / 1)^2) = -16.76,
    # so v + 0.25 a < 0: the HV stops (floored at 0), never reverses
    assert IdmHuman(IDM, DT).start(1.0, 0.0).advance(0.0, 1.0) == 0.0
    # the leader's length comes off the loop's gap: 30 m with a 5 m leader is the 25 m above
    assert IdmHuman(IDM, DT, 5.0).start(16.0, 15.0).advance(15.0, 30.0) == pytest.approx(
        HAND_V[0], abs=1e-6)


def test_project_idm_positions_are_ballistic():
    p_hv, v_hv = follow_ballistic(IdmHuman(IDM, DT), np.array([25.0, 28.75]),
                                  np.array([15.0, 15.0]), 0.0, 16.0)
    assert v_hv[1] == pytest.approx(HAND_V[0], abs=1e-6)
    assert p_hv[1] == pytest.approx(HAND_DX1, abs=1e-6)


def test_sumo_plant_reproduces_a_hand_checked_trajectory(sumo_idm):
    """Through the plant protocol, as the loop drives it: the loop's gap and the last AV's
    velocity in, SUMO's IDM velocity out."""
    plant = sumo_idm.start(16.0, 15.0, np.random.default_rng(0))
    assert plant.v_mps == 16.0
    assert plant.advance(15.0, 25.0) == pytest.approx(HAND_V[0], abs=1e-6)
    assert plant.advance(15.0, 24.75) == pytest.approx(HAND_V[1], abs=1e-6)
    assert plant.v_mps == pytest.approx(HAND_V[1], abs=1e-6)


def test_sumo_owns_the_hv_motion_ballistically(sumo_idm):
    p_hv, v_hv = follow_trajectory(sumo_idm, np.array([25.0, 28.75]), np.array([15.0, 15.0]),
                                   0.0, 16.0)
    assert v_hv[1] == pytest.approx(HAND_V[0], abs=1e-6)
    assert p_hv[1] == pytest.approx(HAND_DX1, abs=1e-6)


def braking_trajectory(steps: int = 240):
    """The last AV: 15 m/s, brakes at 3 m/s^2 from 5 s to a stop, waits, accelerates at
    1 m/s^2 from 30 s to 40 s (forward Euler, as the loop's AVs)."""
    t = DT * np.arange(steps)
    a = np.where((t >= 5) & (t < 10), -3.0, np.where((t >= 30) & (t < 40), 1.0, 0.0))
    v = np.empty(steps + 1)
    v[0] = 15.0
    for k in range(steps):
        v[k + 1] = max(0.0, v[k] + DT * a[k])
    return np.concatenate([[0.0], np.cumsum(DT * v[:-1])]), v


def test_cross_check_sumo_idm_against_the_project_idm(sumo_idm):
    p_av, v_av = braking_trajectory()
    record = cross_check(p_av, v_av, -23.0, 16.0, IDM, DT, ROAD)
    assert record["min_v_hv_mps"] == 0.0                 # the HV comes to a stop
    assert record["max_abs_position_error_m"] < 1e-6
    assert record["max_abs_velocity_error_mps"] < 1e-6


def test_krauss_draws_from_the_run_seed():
    human = SumoHuman("sumo_krauss", krauss_vtype(0.5, 36.0), DT, 5000.0, 50.0)

    def run(seed):
        plant = human.start(15.0, 15.0, np.random.default_rng(seed))
        return [plant.advance(15.0, 30.0 - 0.1 * k) for k in range(40)]

    try:
        assert run(3) == run(3)
        assert run(3) != run(4)
    finally:
        SumoSession.close()
    assert run_seed(np.random.default_rng(17)) == 17
    with pytest.raises(ValueError, match="default_rng"):
        run_seed(np.random.Generator(np.random.PCG64(np.random.SeedSequence(1, spawn_key=(2,)))))


def test_a_failed_sumo_start_is_a_clear_error(tmp_path):
    message = r"did not start(.|\n)*missing\.net\.xml(.|\n)*is not accessible"
    with pytest.raises(SumoStartError, match=message):
        SumoSession.load(["--net-file", str(tmp_path / "missing.net.xml")],
                         tmp_path / "errors.log")
    assert not SumoSession._started
    with pytest.raises(ValueError, match="speed limit"):
        write_network(tmp_path, 5000.0, 0.0)


def test_a_failed_netconvert_is_a_clear_error(tmp_path, monkeypatch):
    import mixedplatoon.sim.sumo_human as sumo_human

    monkeypatch.setattr(sumo_human, "EDGE", 'bad" from="nowhere')
    with pytest.raises(SumoStartError, match=r"netconvert failed(.|\n)*Error: attribute 'from'"):
        sumo_human.write_network(tmp_path, 5000.0, 50.0)


def test_no_sumo_process_survives_a_test(sumo_idm, tmp_path):
    before = os_children()
    write_network(tmp_path, 2000.0, 30.0)
    plant = sumo_idm.start(10.0, 10.0, np.random.default_rng(1))
    for _ in range(5):
        plant.advance(10.0, 20.0)
    assert os_children() == before == []


def test_no_sumo_process_survives_a_job(tmp_path):
    """The prepare job of a SUMO human (netconvert, libsumo started) run as a process: once it
    exits, no process it started is left. This test process is made a child subreaper, so any
    orphan of the job would become its child (Linux)."""
    libc = ctypes.CDLL(None, use_errno=True)
    assert libc.prctl(36, 1, 0, 0, 0) == 0                  # PR_SET_CHILD_SUBREAPER
    human = {"name": "sumo_krauss", "sigma": 0.5, "max_speed_mps": 36.0, "sumo": ROAD}
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    job = subprocess.Popen([sys.executable, "-m", "mixedplatoon.studies.monte_carlo", "prepare",
                            "--human", json.dumps(human), "--params", json.dumps({"dt_s": DT}),
                            "--out-dir", str(tmp_path)], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    out, _ = job.communicate(timeout=120)
    assert job.returncode == 0, out
    assert os_children() == []
    record = make_human({"name": "sumo_krauss"}, None, None, tmp_path / "human.npz", None)
    assert record.vtype["sigma"] == 0.5 and record.dt_s == DT


def test_sumo_idm_reads_the_pooled_fit():
    assert read_idm_parameters(FIXTURE) == IDM
    record = sumo_record({"name": "sumo_idm", "sumo": ROAD}, DT, FIXTURE)
    assert record["vtype"]["tau"] == 1.2 and record["vtype"]["minGap"] == 2.0
    assert record["vtype"]["stepping"] == DT
    with pytest.raises(ValueError, match=r"car_following\.json"):
        sumo_record({"name": "sumo_idm", "sumo": ROAD}, DT, None)


def test_sumo_idm_in_the_closed_loop_is_the_project_idm(sumo_idm):
    """The timed closed loop with SUMO's IDM HV (controllers one after the other) and with this
    project's IDM plant: the same HV (to rounding), so the same decisions."""
    from mixedplatoon.sim.platoon import Scenario
    from mixedplatoon.sim.timing import run_controllers
    from test_closed_loop import SCENARIO
    from test_mpc import ARX, CONTROL, synthetic_gp

    scenario = Scenario.from_config("t", {**SCENARIO, "duration_s": 10.0})
    params, sparse = {**CONTROL, "timing_repeats": 2}, synthetic_gp("sparse", n=150, seed=1)
    runs = {name: run_controllers(ARX, None, sparse, params, scenario, human=h)
            for name, h in (("sumo", sumo_idm), ("own", IdmHuman(IDM, DT)))}
    for controller in ("nominal", "gpmpc"):
        sumo, own = runs["sumo"][controller][0], runs["own"][controller][0]
        assert runs["sumo"][controller][1]["human"] == "sumo_idm"
        assert np.max(np.abs(sumo["v_hv"] - own["v_hv"])) < 1e-9
        assert np.max(np.abs(sumo["a_av2"] - own["a_av2"])) < 1e-6
        assert sumo["v_hv"].iloc[-1] > 5.0                  # the HV followed, it did not stall


def test_both_sumo_humans_run_in_both_scenarios_and_the_closed_loop():
    """The config's Monte Carlo has a cell per SUMO human, scenario and controller, and the
    closed-loop table a scenario per SUMO human."""
    import yaml

    from mixedplatoon.studies.mc_cells import SUMO_HUMANS, configured_cells

    config = yaml.safe_load((SRC.parent / "workflow" / "config.yaml").read_text())
    cells = {(c.scenario, c.controller, c.human) for c in configured_cells(config)}
    for scenario in config["monte_carlo"]["scenarios"]:
        for controller in ("nominal", "gpmpc"):
            assert {(scenario, controller, h) for h in SUMO_HUMANS} <= cells
    humans = {entry.get("human") for entry in config["scenarios"].values()}
    assert set(SUMO_HUMANS) <= humans


def test_the_gp_mpc_hv_gap_band_skips_the_sumo_scenarios():
    """The GP-MPC's HV-gap band holds it to its promise with the human its GP models; a
    scenario with a SUMO human is reported by a warning band instead."""
    from mixedplatoon.report.bands import expand_band

    config = {"scenarios": {"a": {"n_av": 2}, "b": {"n_av": 2, "human": "sumo_idm"}}}
    band = {"name": "gap in {s}", "for_each": {"s": "@model_scenarios"}, "metric": "x:{s}",
            "min": 1.0}
    assert [b["name"] for b in expand_band(band, config)] == ["gap in a"]
    assert len(expand_band({**band, "for_each": {"s": "@scenarios"}}, config)) == 2
