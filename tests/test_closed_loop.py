"""The control stage: scenarios (platoon), the simulated human (human), the loop (simulation),
the timing harness (timing), metrics, the CLIs (closed_loop, closed_loop_tables), the solver
benchmark (bench_mpc) and the sensitivity stage."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mixedplatoon.control.mpc import (
    RETRY_SOLVER_OPTIONS,
    MpcController,
    MpcSettings,
    StepStatus,
)
from mixedplatoon.control.mpc_records import FALLBACK_STATUSES
from mixedplatoon.core.contract import SOLVER_BENCHMARK_COLUMNS, trace_columns
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.conformal import ConformalTightening
from mixedplatoon.models.gp_predict import exact_mean_predictor
from mixedplatoon.sim import timing
from mixedplatoon.sim.human import ArxGpHuman, start_lanes
from mixedplatoon.sim.metrics import control_cost, retried_steps, summarise
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.simulation import (
    ClosedLoop,
    LoopSettings,
    PlatoonLanes,
    closed_loop_steps,
    measurement,
    simulate,
    simulate_lockstep,
)
from mixedplatoon.sim.timing import run_controllers
from mixedplatoon.studies import bench_mpc, closed_loop, closed_loop_tables, sensitivity
from test_mpc import ARX, CONTROL, synthetic_gp

SCENARIO = {"n_av": 2, "duration_s": 15.0, "reference_mps": [[0.0, 20.0], [8.0, 10.0]],
            "initial_positions_m": [0.0, -24.0, -48.0], "initial_velocities_mps": 0.0}


@pytest.fixture(scope="module")
def gps():
    return synthetic_gp("exact", n=150, seed=1), synthetic_gp("sparse", n=150, seed=1)


def test_scenario_from_positions_or_gaps():
    a = Scenario.from_config("a", SCENARIO)
    assert a.p0_av_m == (0.0, -24.0) and a.p0_hv_m == -48.0 and a.v0_av_mps == (0.0, 0.0)
    b = Scenario.from_config("b", {**{k: v for k, v in SCENARIO.items()
                                      if k != "initial_positions_m"},
                                   "n_av": 3, "initial_gaps_m": [25.0, 30.0, 22.0],
                                   "initial_velocities_mps": [10, 11, 12, 13]})
    assert b.p0_av_m == (0.0, -25.0, -55.0) and b.p0_hv_m == -77.0
    assert b.v0_av_mps == (10.0, 11.0, 12.0) and b.v0_hv_mps == 13.0
    np.testing.assert_array_equal(a.reference(np.array([0.0, 7.75, 8.0, 14.0])),
                                  [20.0, 20.0, 10.0, 10.0])


@pytest.mark.parametrize("entry, message", [
    ({"initial_positions_m": [0.0, -24.0]}, "initial_positions_m has 2 values, expected"),
    ({"initial_gaps_m": 24.0}, "exactly one of"),
    ({"reference_mps": [[1.0, 20.0]]}, "start at 0"),
    ({"n_av": 0}, "n_av = 0"),
    ({"initial_velocities_mps": [0.0, 0.0]}, "initial_velocities_mps has 2 values"),
])
def test_scenario_errors_name_the_scenario_and_key(entry, message):
    with pytest.raises(ValueError, match=message) as err:
        Scenario.from_config("bad_one", {**SCENARIO, **entry})
    assert "bad_one" in str(err.value)


def test_plant_is_arx_plus_gp_mean_on_its_own_arx_history(gps):
    """v_arx[k+1] from its own ARX history and the last AV's, v_hv[k+1] = max(0, v_arx[k+1] +
    mu(v_hv[k], v_last[k])); before the start both held their initial velocities (here 3, 5)."""
    exact, _ = gps
    plant = ArxGpHuman(ARX, exact, 0.0).start(3.0, 5.0, np.random.default_rng(0))
    v_last = np.concatenate([np.full(4, 5.0), np.random.default_rng(0).uniform(0, 20, 30)])
    v_arx, v_hv = np.full(34, 3.0), np.full(34, 3.0)
    for k in range(3, 33):
        v_hv[k + 1] = plant.advance(v_last[k], 30.0)
        v_arx[k + 1] = (-np.dot(ARX.c, v_arx[k - 3:k + 1][::-1])
                        + np.dot(ARX.b, v_last[k - 3:k + 1][::-1]))
        mean, _ = exact.predict(np.array([[v_hv[k], v_last[k]]]))
        assert v_hv[k + 1] == pytest.approx(max(0.0, v_arx[k + 1] + mean[0]), abs=1e-12)
        assert plant.v_mps == v_hv[k + 1]
    assert np.any(v_hv[4:] > 0.0) and np.any(v_arx[4:] + 1.0 < v_hv[4:] + 1.0)


def test_measurement_delays_the_hv_velocity_only():
    s = MpcSettings.from_params(CONTROL)
    sc = Scenario.from_config("m", SCENARIO)
    n = 10
    t = 0.25 * np.arange(n)
    v_av = np.column_stack([np.arange(n) + 100.0, np.arange(n) + 200.0])
    v_hv = np.arange(n) + 300.0
    zeros = np.zeros((n, 2))
    for delay in (0, 1):
        loop = LoopSettings(delay, False, 0.0)
        m = measurement(6, sc, s, loop, t, zeros, v_av, np.zeros(n), v_hv)
        assert m.v_hv_mps == 306.0 - delay
        np.testing.assert_array_equal(m.v_hv_hist_mps, 305.0 - delay - np.arange(4))
        np.testing.assert_array_equal(m.v_last_hist_mps, [205.0, 204.0, 203.0, 202.0])
        np.testing.assert_array_equal(m.v_av_mps, [106.0, 206.0])
    early = measurement(1, sc, s, LoopSettings(1, True, 0.0), t, zeros, v_av, np.zeros(n), v_hv)
    assert early.v_hv_mps == 300.0 and list(early.v_hv_hist_mps) == [0.0] * 4   # before t = 0
    assert list(early.v_ref_mps) == list(sc.reference(0.25 + 0.25 * np.arange(7)))


@pytest.mark.parametrize(("delay", "preview"), [(0, False), (1, True), (2, False)])
def test_loop_states_measure_what_measurement_defines(gps, delay, preview):
    """The loops' views into their padded arrays (PlatoonLanes.measurement and .measured,
    what closed_loop_steps and the Monte Carlo's lanes hand the controller) hold at every step
    what measurement() defines from the run's samples, lane by lane, to the bit."""
    s = MpcSettings.from_params(CONTROL)
    sc = Scenario.from_config("m", {**SCENARIO, "initial_velocities_mps": [3.0, 4.0, 5.0]})
    loop = LoopSettings(delay, preview, 0.0)
    state = PlatoonLanes(sc, s, loop, 2)
    state.start()
    plants = start_lanes(ArxGpHuman(ARX, gps[0], 0.0), sc.v0_hv_mps, sc.v0_av_mps[-1], [None] * 2)
    rng = np.random.default_rng(2)
    for k in range(state.K):
        state.advance(k, rng.uniform(-2.0, 2.0, (2, 2)), plants)
    for lane in range(2):
        samples = [state.lane(name, lane) for name in ("p_av", "v_av", "p_hv", "v_hv")]
        for k in range(state.K):
            want = measurement(k, sc, s, loop, state.t_s, *samples)
            got, measured = state.measurement(k, lane), state.measured(k)
            for field, a, b, c in zip(want._fields, want, got, measured):
                row = np.broadcast_to(c, (2, *np.shape(c)[-1:]))[lane]
                assert np.array_equal(a, b) and np.array_equal(np.ravel(a), row), (field, k)


@pytest.mark.parametrize("n_av", [1, 3, 5])
def test_platoons_of_any_size_build_and_run(n_av, gps):
    exact, sparse = gps
    entry = {"n_av": n_av, "duration_s": 12.0, "reference_mps": [[0.0, 22.0], [6.0, 8.0]],
             "initial_gaps_m": 24.0, "initial_velocities_mps": 0.0}
    sc = Scenario.from_config(f"n{n_av}", entry)
    runs = run_controllers(ARX, exact, sparse, CONTROL, sc)
    for name, (frame, meta) in runs.items():
        assert list(frame.columns) == trace_columns(n_av)
        assert len(frame) == 48
        numeric = frame.drop(columns=["status", "solver_status"])
        assert np.all(np.isfinite(numeric.to_numpy(dtype=float))), name
        np.testing.assert_allclose(frame["gap_hv"], frame[f"p_av{n_av}"] - frame["p_hv"])
        s = meta["summary"]
        assert s["failed_steps"] == 0 and s["steps"] == 48
        assert s["min_gap_hv"] >= 20.0 - 1e-3
        if n_av > 1:
            assert s["min_gap_av"] >= 20.0 - 1e-3
        else:
            assert np.isnan(s["min_gap_av"])
        assert meta["final_state"]["t"] == 12.0
        assert meta["arx_dt_s"] == ARX.dt_s and meta["loop_dt_s"] == 0.25
    assert runs["nominal"][0]["tightening"].max() == 0.0
    assert runs["gpmpc"][0]["tightening"].max() > 0.0


def test_states_follow_the_double_integrator_and_the_plant(gps):
    exact, sparse = gps
    sc = Scenario.from_config("s", SCENARIO)
    frame, meta = run_controllers(ARX, exact, sparse, CONTROL, sc)["gpmpc"]
    T = 0.25
    for i in (1, 2):
        p, v, a = (frame[f"{q}_av{i}"].to_numpy() for q in "pva")
        np.testing.assert_allclose(np.diff(v), T * a[:-1], atol=1e-12)
        np.testing.assert_allclose(np.diff(p), T * v[:-1], atol=1e-9)
    np.testing.assert_allclose(np.diff(frame["p_hv"]), T * frame["v_hv"][:-1], atol=1e-9)
    final = meta["final_state"]
    assert final["p_av"][0] == pytest.approx(frame["p_av1"].iloc[-1] + T * frame["v_av1"].iloc[-1])
    assert final["p_hv"] == pytest.approx(frame["p_hv"].iloc[-1] + T * frame["v_hv"].iloc[-1])


@pytest.mark.parametrize(("delay", "preview"), [(0, False), (1, True)])
def test_the_step_is_measure_solve_apply_advance(gps, delay, preview):
    """simulate()'s run (ClosedLoop.step, one lane) is, to the bit, the closed loop spelled out:
    per step the measurement measurement() defines, MpcController.solve with the previous
    plan's GP terms and warm start (after one warm-up solve on the initial state), its first
    acceleration into the double integrators (eq. 9), the HV's plant advanced on the last AV's
    velocity and the HV gap at k."""
    exact, sparse = gps
    sc = Scenario.from_config("r", {**SCENARIO, "initial_velocities_mps": [3.0, 4.0, 5.0]})
    s = MpcSettings.from_params(CONTROL)
    loop = LoopSettings(delay, preview, 0.0)
    human = ArxGpHuman(ARX, exact, 0.0)
    c = MpcController.for_predictor(s, ARX, 2, sparse)
    got = simulate(sc, c, human, loop, seed=3)
    c.reset_solver()
    K, T = len(got.status), s.dt_s
    t_s = T * np.arange(K + 1)
    p_av, v_av = np.full((K + 1, 2), np.nan), np.full((K + 1, 2), np.nan)
    p_hv, v_hv, a_av = np.full(K + 1, np.nan), np.full(K + 1, np.nan), np.full((K + 1, 2), np.nan)
    p_av[0], v_av[0], p_hv[0], v_hv[0] = sc.p0_av_m, sc.v0_av_mps, sc.p0_hv_m, sc.v0_hv_mps
    plant = human.start(sc.v0_hv_mps, sc.v0_av_mps[-1], np.random.default_rng(3))
    c.solve(measurement(0, sc, s, loop, t_s, p_av, v_av, p_hv, v_hv), None, None)
    previous, status = None, []
    for k in range(K):
        meas = measurement(k, sc, s, loop, t_s, p_av, v_av, p_hv, v_hv)
        plan = c.solve(meas, None if previous is None else previous.gp_next, previous)
        previous, a_av[k] = plan, plan.first_acceleration
        status.append(plan.status)
        v_av[k + 1] = v_av[k] + T * a_av[k]
        p_av[k + 1] = p_av[k] + T * v_av[k]
        p_hv[k + 1] = p_hv[k] + T * v_hv[k]
        v_hv[k + 1] = plant.advance(float(v_av[k, -1]), float(p_av[k, -1] - p_hv[k]))
    for name, want in [("p_av_m", p_av), ("v_av_mps", v_av), ("a_av_mps2", a_av),
                       ("p_hv_m", p_hv), ("v_hv_mps", v_hv)]:
        np.testing.assert_array_equal(getattr(got, name), want, err_msg=name)
    assert list(got.status) == status


def test_every_recorder_sees_every_step_between_plan_and_advance(gps):
    """ClosedLoop.step tells each recorder of step k once, in order, after the controller's
    plans (the accelerations it then applies) and before the plant's advance (the states at
    k + 1 not yet written); the traced loop hands its extra recorders every step too."""
    exact, sparse = gps
    sc = Scenario.from_config("r", SCENARIO)
    loop = LoopSettings.from_params(CONTROL)
    c = MpcController.for_predictor(MpcSettings.from_params(CONTROL), ARX, 2, sparse)

    class Spy:
        def __init__(self):
            self.seen = []

        def record(self, k, run):
            a = run.lanes.first_acceleration.copy()
            assert np.array_equal(a[0], run.lanes.plan(0).first_acceleration)
            self.seen.append((k, a, run.state.p_av[k + 1].copy()))

    run = ClosedLoop(sc, c, loop, 2)
    run.start(ArxGpHuman(ARX, exact, 0.0), [None, None])
    run.state.p_av.fill(np.nan)
    run.state.start()
    spies = (Spy(), Spy())
    for k in range(run.K):
        run.step(k, spies)
    for spy in spies:
        assert [k for k, _, _ in spy.seen] == list(range(run.K))
        for k, a, p_next in spy.seen:
            np.testing.assert_array_equal(run.state.a_av[k], a)
            assert np.all(np.isnan(p_next)), k
    traced = Spy()
    trace = simulate(sc, c, ArxGpHuman(ARX, exact, 0.0), loop, recorders=(traced,))
    assert [k for k, _, _ in traced.seen] == list(range(len(trace.status)))
    np.testing.assert_array_equal(np.stack([a[0] for _, a, _ in traced.seen]),
                                  trace.a_av_mps2[:-1])


def test_lockstep_gives_the_same_runs_as_separate_ones(gps):
    exact, sparse = gps
    sc = Scenario.from_config("l", SCENARIO)
    loop = LoopSettings.from_params(CONTROL)
    human = ArxGpHuman(ARX, exact, 0.0)
    s = MpcSettings.from_params(CONTROL)
    build = lambda: MpcController.for_predictor(s, ARX, 2, sparse)  # noqa: E731
    alone = simulate(sc, build(), human, loop)
    rng = np.random.default_rng
    both = simulate_lockstep({"x": closed_loop_steps(sc, build(), human, loop, rng(0)),
                              "y": closed_loop_steps(sc, build(), human, loop, rng(0))})
    for trace in both.values():
        np.testing.assert_array_equal(trace.a_av_mps2, alone.a_av_mps2)
        np.testing.assert_array_equal(trace.p_hv_m, alone.p_hv_m)


def test_timed_runs_take_per_step_medians_and_report_the_raw_worst(gps, monkeypatch):
    exact, sparse = gps
    sc = Scenario.from_config("t", SCENARIO)
    loop = LoopSettings.from_params({**CONTROL, "timing_repeats": 3})
    human = ArxGpHuman(ARX, exact, 0.0)
    s = MpcSettings.from_params(CONTROL)
    controllers = {"gpmpc": MpcController.for_predictor(s, ARX, 2, sparse)}
    runs = []
    real = timing.simulate_lockstep

    def recording(loops):
        runs.append(real(loops))
        return runs[-1]

    monkeypatch.setattr(timing, "simulate_lockstep", recording)
    traces, timings = timing.simulate_timed(sc, controllers, human, loop)
    assert len(runs) == 3
    raw = np.stack([run["gpmpc"].step_s for run in runs])
    np.testing.assert_array_equal(traces["gpmpc"].step_s, np.median(raw, axis=0))
    np.testing.assert_array_equal(traces["gpmpc"].a_av_mps2, runs[0]["gpmpc"].a_av_mps2)
    t = timings["gpmpc"]
    assert t["timing_repeats"] == 3 and t["max_step_any_repeat_s"] == np.nanmax(raw)
    np.testing.assert_allclose(t["mean_step_per_repeat_s"], np.nanmean(raw, axis=1))


def test_timed_runs_refuse_a_loop_that_is_not_deterministic(gps):
    exact, _ = gps
    sc = Scenario.from_config("t", SCENARIO)
    loop = LoopSettings.from_params({**CONTROL, "timing_repeats": 2})
    s = MpcSettings.from_params(CONTROL)
    calls = iter(range(10**6))

    class DriftingHuman(ArxGpHuman):      # its HV drifts a little more on every call
        def gp_mean(self, v_hv_mps, v_last_mps):
            return 1e-9 * next(calls)

    human = DriftingHuman(ARX, exact, 0.0)
    with pytest.raises(RuntimeError, match=r"controller 'nominal': timing run 2 .*timing_repeats"):
        timing.simulate_timed(sc, {"nominal": MpcController.for_predictor(s, ARX, 2)}, human,
                              loop)


@dataclasses.dataclass(frozen=True)
class NoisyHuman:
    """A random human for the tests: the ARX's velocity plus N(0, 0.3^2) m/s every step, drawn
    from the generator the run gives it."""

    arx: ArxModel

    def start(self, v0_hv_mps, v0_last_mps, rng):
        return NoisyPlant(ArxGpHuman(self.arx, None, 0.0).start(v0_hv_mps, v0_last_mps), rng)


@dataclasses.dataclass
class NoisyPlant:
    arx_plant: object
    rng: np.random.Generator
    v_mps: float = 0.0

    def advance(self, v_last_mps, gap_m):
        self.v_mps = self.arx_plant.advance(v_last_mps, gap_m) + 0.3 * self.rng.standard_normal()
        return self.v_mps


def test_a_random_human_enters_the_timed_loop_through_its_seed(gps):
    """The plant draws only from the generator it is given: the repeats of the timing harness
    see the same draws (same decisions), another seed gives another run."""
    sc = Scenario.from_config("t", SCENARIO)
    loop = LoopSettings.from_params({**CONTROL, "timing_repeats": 2})
    s = MpcSettings.from_params(CONTROL)

    human = NoisyHuman(ARX)
    nominal = {"nominal": MpcController.for_predictor(s, ARX, 2)}
    first, _ = timing.simulate_timed(sc, nominal, human, loop, seed=7)
    again, _ = timing.simulate_timed(sc, nominal, human, loop, seed=7)
    other, _ = timing.simulate_timed(sc, nominal, human, loop, seed=8)
    np.testing.assert_array_equal(first["nominal"].v_hv_mps, again["nominal"].v_hv_mps)
    assert not np.array_equal(first["nominal"].v_hv_mps, other["nominal"].v_hv_mps)
    deterministic, _ = timing.simulate_timed(sc, nominal, ArxGpHuman(ARX, None, 0.0), loop)
    assert not np.array_equal(first["nominal"].v_hv_mps, deterministic["nominal"].v_hv_mps)


def test_infeasible_start_runs_with_slack_and_reports_it(gps):
    exact, sparse = gps
    entry = {"n_av": 2, "duration_s": 10.0, "reference_mps": [[0.0, 15.0]],
             "initial_positions_m": [0.0, -24.0, -36.0], "initial_velocities_mps": 15.0}
    sc = Scenario.from_config("too_close", entry)
    for name, (frame, meta) in run_controllers(ARX, exact, sparse, CONTROL, sc).items():
        s = meta["summary"]
        assert s["failed_steps"] == 0, name
        assert s["slack_steps"] > 0 and s["max_slack_m"] >= 8.0 - 1e-6
        assert frame["status"].iloc[0] == StepStatus.SLACK
        assert s["min_gap_hv"] == pytest.approx(12.0)
        assert frame["gap_hv"].iloc[-1] > 20.0 - 1e-3       # recovered


def test_forced_solver_failures_are_recorded_and_the_loop_goes_on(gps):
    exact, sparse = gps
    sc = Scenario.from_config("fail", {**SCENARIO, "duration_s": 5.0})
    # IPOPT stopped after one iteration: every solve fails.
    always = {**CONTROL, "solver": "ipopt", "solver_options": {"ipopt": {
        "print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "max_iter": 1}}}}
    for name, (frame, meta) in run_controllers(ARX, exact, sparse, always, sc).items():
        assert meta["summary"]["failed_steps"] == len(frame) == 20, name
        assert set(frame["status"]) <= set(FALLBACK_STATUSES)
        assert frame["status"].iloc[0] == "fallback_brake"      # no plan yet: full braking
        assert frame["solver_status"].str.contains("Maximum_Iterations_Exceeded").all()
        assert np.all(frame[["v_av1", "v_av2"]].to_numpy() >= -1e-9)   # braking never reverses
    # qpOASES allowed one working-set change: some solves fail, each one is counted.
    sometimes = {**CONTROL, "solver": "qpoases",
                 "solver_options": {"qpoases": {"printLevel": "none", "nWSR": 1}}}
    for name, (frame, meta) in run_controllers(ARX, exact, sparse, sometimes, sc).items():
        failed = frame["status"].isin(FALLBACK_STATUSES)
        assert 0 < failed.sum() == meta["summary"]["failed_steps"], name
        assert (frame.loc[failed, "solver_status"] != "").all()
        assert (frame.loc[~failed, "solver_status"] == "").all()


def test_control_cost_is_eq_18_summed_over_steps_and_avs():
    s = MpcSettings.from_params(CONTROL)
    frame = pd.DataFrame({"v_ref": [20.0, 20.0], "v_av1": [0.0, 2.0], "v_av2": [0.0, 1.0],
                          "v_av3": [1.0, 1.0], "a_av1": [1.0, 0.5], "a_av2": [0.0, 1.0],
                          "a_av3": [2.0, 0.0]})
    expected = 5 * (20**2 + 18**2) + 5 * (0 + 1 + 1 + 0) + 20 * (1 + 0.25 + 0 + 1 + 4 + 0)
    assert control_cost(frame, 3, s) == pytest.approx(expected)


def _write_gps(tmp_path: Path, gps) -> tuple[Path, Path]:
    exact, sparse = gps
    paths = tmp_path / "exact.npz", tmp_path / "sparse.npz"
    exact.to_npz(paths[0])
    sparse.to_npz(paths[1])
    return paths


def test_command_line_simulate_and_tabulate(tmp_path, gps):
    exact_npz, sparse_npz = _write_gps(tmp_path, gps)
    arx = tmp_path / "arx.json"
    arx.write_text(json.dumps(ARX.to_json()))
    scenarios = {"short": SCENARIO,
                 "solo": {**SCENARIO, "n_av": 1, "initial_positions_m": [0.0, -30.0]}}
    run_dir, fig_dir, table = tmp_path / "closed_loop", tmp_path / "figures", tmp_path / "t.csv"
    conformal = tmp_path / "conformal.json"
    ConformalTightening("paper", 6, 24, {"0.95": [0.2 * j for j in range(1, 7)]}, [99] * 6,
                        ["1_ZH"], "paper").to_json(conformal)
    for name, entry in scenarios.items():
        code = closed_loop.main([
            "--arx", str(arx), "--gp-exact", str(exact_npz), "--gp-sparse",
            str(sparse_npz), "--conformal", str(conformal),
            "--params", json.dumps({**CONTROL, "conformal": {"predictor": "paper"}}),
            "--scenario", json.dumps({"name": name, **entry}), "--out-dir",
            str(run_dir / name)])
        assert code == 0
        job = json.loads((run_dir / name / "manifest.json").read_text())
        assert str(run_dir / name / "gpmpc.csv") in job["outputs"]
        assert str(run_dir / name / "gpmpc_conformal.csv") in job["outputs"]
        assert str(conformal) in job["inputs"]
        assert job["params"]["scenario"] == {"name": name, **entry}
    assert not fig_dir.exists(), "the timed job draws nothing"
    args = ["--params", json.dumps(CONTROL), "--scenarios", json.dumps(scenarios),
            "--run-dir", str(run_dir), "--out", str(table), "--fig-dir", str(fig_dir),
            "--inputs", str(arx), str(exact_npz), str(sparse_npz)]
    assert closed_loop_tables.main(args) == 0
    out = pd.read_csv(table)
    assert list(out.columns[:7]) == ["scenario", "controller", "n_av", "final_p_av1",
                                     "final_p_av2", "final_p_hv", "min_gap_av"]
    assert set(zip(out["scenario"], out["controller"])) == {
        (s, c) for s in scenarios for c in ("nominal", "gpmpc", "gpmpc_conformal")}
    conf = out[out["controller"] == "gpmpc_conformal"]
    assert np.allclose(conf["max_tightening_m"], 1.2)     # q_6 at p_def 0.95
    solo = out[out["scenario"] == "solo"]
    assert solo["final_p_av2"].isna().all() and solo["min_gap_av"].isna().all()
    assert (out["timing_repeats"] == CONTROL["timing_repeats"]).all()
    assert (out["max_step_any_repeat_s"] >= out["max_step_s"]).all()
    run = json.loads((run_dir / "short" / "gpmpc.json").read_text())
    row = out[(out["scenario"] == "short") & (out["controller"] == "gpmpc")].iloc[0]
    assert row["max_step_any_repeat_s"] == pytest.approx(run["timing"]["max_step_any_repeat_s"],
                                                         rel=1e-5)
    for stem in ["closed_loop_short_nominal", "closed_loop_short_gpmpc",
                 "closed_loop_short_gpmpc_conformal",
                 "closed_loop_short_gap_overlay", "closed_loop_solo_gap_overlay"]:
        assert (fig_dir / f"{stem}.png").stat().st_size > 0 and (fig_dir / f"{stem}.pdf").exists()
    trace = pd.read_csv(run_dir / "short" / "gpmpc.csv")
    assert np.max(np.abs(trace["p_av2"] - trace["p_hv"] - trace["gap_hv"])) < 1e-9
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert str(table) in manifest["outputs"] and str(arx) in manifest["inputs"]
    assert manifest["params"]["scenarios"] == scenarios


def test_tabulate_refuses_a_missing_trace_and_writes_nothing(tmp_path):
    table = tmp_path / "t.csv"
    code = closed_loop_tables.main(["--params", json.dumps(CONTROL), "--scenarios",
                             json.dumps({"short": SCENARIO}), "--run-dir", str(tmp_path),
                             "--out", str(table), "--fig-dir", str(tmp_path / "f")])
    assert code == 2
    assert not table.exists() and not (tmp_path / "manifest.json").exists()


def test_summary_counts_the_final_state(gps):
    s = MpcSettings.from_params(CONTROL)
    frame = pd.DataFrame({"t": [0.0], "v_ref": [0.0], "p_av1": [10.0], "v_av1": [0.0],
                          "a_av1": [0.0], "p_hv": [-15.0], "v_hv": [0.0], "gap_hv": [25.0],
                          "tightening": [0.0], "step_s": [1e-4], "status": ["ok"],
                          "slack_m": [0.0], "solver_status": [""]})
    row = summarise(frame, {"p_av": [30.0], "p_hv": 12.0}, "x", "nominal", 1, s)
    assert row["final_p_av1"] == 30.0 and row["min_gap_hv"] == 18.0


def test_retried_steps_count_the_steps_the_retry_answered():
    """A step counts when its solver status starts with the retry's prefix and it did not
    fall back; a retry that failed too (a fallback) is a failed step only."""
    retried = "piqp_native retry: dual_active_set: iteration limit"
    frame = pd.DataFrame({
        "status": ["ok", "ok", "slack", "fallback_brake", "fallback_shift"],
        "solver_status": ["", retried, retried,
                          "dual_active_set: iteration limit; piqp_native retry: "
                          "PIQP_MAX_ITER_REACHED", retried]})
    assert retried_steps(frame) == 2


def test_a_closed_loop_answered_by_the_retry_has_no_failed_step(gps):
    """The dual active-set method allowed no step (it solves only a problem whose
    equality-constrained minimiser violates nothing; here the first seconds' are not: the
    lead accelerates at its bound, the others close up to gaps of 20.5 m): PIQP answers every
    other problem, and the closed-loop row counts those steps as retried, none as failed."""
    exact, sparse = gps
    options = {**CONTROL["solver_options"], "dual_active_set": {"max_iter": 0},
               "piqp_native": RETRY_SOLVER_OPTIONS["piqp_native"]}
    params = {**CONTROL, "formulation": "sparse", "sparse_solver": "dual_active_set",
              "solver_options": options}
    s = MpcSettings.from_params(params)
    sc = Scenario.from_config("r", {**SCENARIO, "duration_s": 3.0, "reference_mps": [[0.0, 35.0]],
                                    "initial_positions_m": [0.0, -20.5, -41.0],
                                    "initial_velocities_mps": 10.0})
    trace = simulate(sc, MpcController.for_predictor(s, ARX, 2, sparse),
                     ArxGpHuman(ARX, exact, 0.0), LoopSettings.from_params(params))
    frame = trace.to_frame()
    row = summarise(frame, trace.final_state(), "r", "gpmpc", 2, s)
    answered = [status.startswith("piqp_native retry: dual_active_set: iteration limit")
                for status in frame["solver_status"]]
    assert row["failed_steps"] == 0 and row["steps"] == 12
    assert row["retried_steps"] == sum(answered) >= 4     # the start, at the bounds


def test_solver_benchmark_reports_each_case(gps):
    exact, sparse = gps
    params = {**CONTROL, "benchmark": {
        "scenario": "short", "controller": "gpmpc", "rebuilt_steps": 3,
        "published_ipopt_options": {"print_time": False,
                                    "ipopt": {"print_level": 0, "sb": "yes", "max_iter": 30}},
        "cases": [{"solver": "daqp", "rebuild": False}, {"solver": "ipopt", "rebuild": True},
                  {"solver": "hpipm", "rebuild": False}]}}
    sc = Scenario.from_config("short", {**SCENARIO, "duration_s": 2.0})
    table = bench_mpc.benchmark_table(params, ARX, exact, sparse, sc)
    assert list(table.columns) == list(SOLVER_BENCHMARK_COLUMNS)
    assert list(table["steps"]) == [8, 3, 0]
    assert table["max_abs_accel_diff_mps2"].iloc[0] < 1e-6
    assert table["error"].iloc[2] != ""           # HPIPM needs an OCP-structured problem


def test_loop_arx_rounding_reaches_mpc_and_plant(gps):
    exact, sparse = gps
    full = ArxModel(0.1, (-3.02270009, 3.35425017, -1.63287651, 0.30143951),
                    (0.00625383, -0.03026335, 0.0495259, -0.02540332))
    loop = LoopSettings(0, False, 0.0, arx_round_decimals=4)
    assert loop.loop_arx(full) == ARX
    assert LoopSettings(0, False, 0.0).loop_arx(full) is full
    sc = Scenario.from_config("r", {**SCENARIO, "duration_s": 3.0, "reference_mps": [[0.0, 35.0]],
                                    "initial_positions_m": [0.0, -20.5, -41.0],
                                    "initial_velocities_mps": 10.0})
    runs = run_controllers(full, exact, sparse, {**CONTROL, "arx_round_decimals": 4}, sc)
    assert runs["gpmpc"][1]["arx"] == ARX.to_json()


def test_sensitivity_cases_change_the_plant_and_settings(gps):
    exact, sparse = gps
    sc = Scenario.from_config("s", {**SCENARIO, "duration_s": 5.0})
    cases = [{"label": "as configured"}, {"label": "x4", "plant_lengthscale_factor": 4.0},
             {"label": "no GP", "plant": "none"},
             {"label": "delayed", "control": {"hv_velocity_delay_steps": 1}}]
    table = sensitivity.sensitivity_table(ARX, exact, sparse, (exact.points, _targets(exact)),
                                          CONTROL, sc, cases)
    assert list(table["case"]) == [c["label"] for c in cases for _ in range(2)]
    assert list(table["controller"]) == ["nominal", "gpmpc"] * 4
    hv = table.set_index(["case", "controller"])["final_p_hv"]
    assert hv["x4", "gpmpc"] != hv["as configured", "gpmpc"] != hv["no GP", "gpmpc"]
    refit = exact_mean_predictor(exact.points, _targets(exact), exact.lengthscales,
                                 exact.outputscale, exact.noise_variance)
    x = np.random.default_rng(2).uniform(0, 30, (5, 2))
    np.testing.assert_allclose(refit.cross_kernel(x) @ refit.alpha, exact.predict(x)[0],
                               atol=1e-8)
    with pytest.raises(ValueError, match="plant 'gp'"):
        sensitivity.sensitivity_table(ARX, exact, sparse, None, CONTROL, sc,
                                      [{"label": "bad", "plant": "gp"}])


def test_sensitivity_cases_share_controllers_and_run_untimed(gps, monkeypatch):
    """Cases with the same control keys reuse one build of each controller, and a reused
    controller takes the decisions of a fresh one; the cases run timing_repeats times."""
    exact, sparse = gps
    sc = Scenario.from_config("s", {**SCENARIO, "duration_s": 5.0})
    cases = [{"label": "as configured"}, {"label": "no GP", "plant": "none"},
             {"label": "delayed", "control": {"hv_velocity_delay_steps": 1}},
             {"label": "sparse plant", "plant": "sparse"}]
    builds = []
    build = timing.build_controller
    monkeypatch.setattr(timing, "build_controller", lambda *a: builds.append(a[1]) or build(*a))
    shared = sensitivity.sensitivity_table(ARX, exact, sparse, None, CONTROL, sc, cases,
                                           timing_repeats=1)
    assert builds == ["nominal", "gpmpc"] * 2        # as configured, then delayed
    assert (shared["timing_repeats"] == 1).all()
    fresh = pd.concat([sensitivity.sensitivity_table(ARX, exact, sparse, None, CONTROL, sc,
                                                     [case], timing_repeats=1)
                       for case in cases], ignore_index=True)
    assert len(builds) == 4 + 2 * len(cases)
    outcome = [c for c in shared.columns if not c.endswith("_s")]
    pd.testing.assert_frame_equal(shared[outcome], fresh[outcome])


def _targets(exact):
    """The training targets of an exact predictor: (K + sigma^2 I) alpha."""
    x = exact.points
    d = (x[:, None, :] - x[None]) / exact.lengthscales
    k = exact.outputscale * np.exp(-0.5 * np.sum(d * d, axis=-1))
    return (k + exact.noise_variance * np.eye(len(x))) @ exact.alpha
