"""Monte Carlo safety (mixedplatoon.studies.monte_carlo, the stochastic humans of
mixedplatoon.sim.human): the lean loop is the closed loop, the humans draw only from their seed,
rows do not depend on the batching, and the config is refused where it cannot work."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from mixedplatoon.control.mpc import MpcController, MpcSettings
from mixedplatoon.control.mpc_records import FALLBACK_STATUSES
from mixedplatoon.sim.human import (
    ArxGpHuman,
    ArxLanes,
    GpMean,
    GpSampleHuman,
    PredictiveStdGrid,
    ResidualReplayHuman,
)
from mixedplatoon.sim.mc_loop import LeanCounts, LeanLoop, parse_step_ranges, run_seeds, step_ranges
from mixedplatoon.sim.metrics import summarise
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.simulation import ClosedLoop, LoopSettings, TraceRecorder, simulate
from mixedplatoon.sim.sumo_human import SumoStartError
from mixedplatoon.studies import mc_cells, monte_carlo
from mixedplatoon.studies.mc_cells import configured_cells
from test_mpc import ARX, CONTROL, synthetic_gp

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = {"n_av": 2, "duration_s": 12.0, "reference_mps": [[0.0, 15.0], [3.0, 0.0]],
            "initial_gaps_m": [22.0, 21.0], "initial_velocities_mps": [15.0, 15.0, 16.0]}


@pytest.fixture(scope="module")
def gps():
    return synthetic_gp("exact", n=150, seed=1), synthetic_gp("sparse", n=150, seed=1)


@pytest.fixture(scope="module")
def grid(gps):
    return PredictiveStdGrid.tabulate(gps[0], -1.0, 36.0, 4, include_noise=True)


def controllers(gps, **overrides):
    s = MpcSettings.from_params({**CONTROL, **overrides})
    return {"nominal": MpcController.for_predictor(s, ARX, 2),
            "gpmpc": MpcController.for_predictor(s, ARX, 2, gps[1])}


# --- the humans ------------------------------------------------------------------------------

def test_gp_mean_is_mean_one_to_the_bit(gps):
    mean = GpMean(gps[0])
    points = np.random.default_rng(3).uniform(-5.0, 40.0, (500, 2))
    assert all(mean(a, b) == gps[0].mean_one(a, b) for a, b in points)


def test_one_point_prediction_is_predict_to_the_bit():
    """The std table's exact queries (GPPredictor.predict_one, the product with L^-1 by blocks
    over its non-zero rows) give predict()'s mean and variance to the bit; for an exact GP
    large enough to gain, the blocks are in use."""
    exact = synthetic_gp("exact", n=600, seed=2)     # L^-1 as the GP stage exports it:
    gp = dataclasses.replace(exact, var_minus=np.tril(exact.var_minus))   # zeros above
    assert gp._one_point_product is not None and gp._one_point_product.saving > 0.3
    points = np.random.default_rng(4).uniform(-10.0, 45.0, (100, 2))
    for include_noise in (False, True):
        for x in points:                  # predict() of one point: a matrix-vector product
            mean, var = gp.predict(x, include_noise=include_noise)
            assert gp.predict_one(x, include_noise) == (mean[0], var[0])


def test_std_grid_interpolates_the_exact_std_and_answers_outside_exactly(gps, grid):
    error = grid.interpolation_error(gps[0], 300, seed=1)
    assert error["max_abs_error_mps"] < 0.01 and error["max_rel_error"] < 0.05
    _, var = gps[0].predict(np.array([[50.0, 3.0]]), include_noise=True)
    assert grid(50.0, 3.0) == pytest.approx(np.sqrt(var[0]), rel=1e-12)
    assert grid.exact_queries == 1
    x0, x1 = grid.axes()
    assert grid(x0[3], x1[5]) == pytest.approx(grid.values[3, 5], rel=1e-12)


def test_gp_sample_with_zero_std_is_the_deterministic_run(gps):
    """The stochastic human with its std switched off is ARX + GP mean, to the bit; with it
    on it is another run."""
    sc = Scenario.from_config("t", SCENARIO)
    loop = LoopSettings.from_params(CONTROL)
    c = controllers(gps)["gpmpc"]
    deterministic = simulate(sc, c, ArxGpHuman(ARX, gps[0], 0.0), loop)
    zero = simulate(sc, c, GpSampleHuman(ARX, gps[0], lambda a, b: 0.0, 0.0), loop, seed=5)
    np.testing.assert_array_equal(zero.v_hv_mps, deterministic.v_hv_mps)
    np.testing.assert_array_equal(zero.a_av_mps2, deterministic.a_av_mps2)
    noisy = simulate(sc, c, GpSampleHuman(ARX, gps[0], lambda a, b: 0.5, 0.0), loop, seed=5)
    assert not np.array_equal(noisy.v_hv_mps, deterministic.v_hv_mps)


def test_a_plant_draws_the_same_numbers_whatever_the_loop_does(gps, grid):
    """Common random numbers: one normal per step (one block per block_steps steps) from the
    run's generator, whatever the last AV does."""
    humans = [GpSampleHuman(ARX, gps[0], grid, 0.0),
              ResidualReplayHuman(ARX, (np.linspace(-1, 1, 30), np.ones(12)), 5, 0.0)]
    for human in humans:
        states = []
        for v_last in (np.full(23, 10.0), np.linspace(0.0, 30.0, 23)):
            rng = np.random.default_rng(11)
            plant = human.start(10.0, 10.0, rng)
            for v in v_last:
                plant.advance(float(v), 30.0)
            states.append(rng.bit_generator.state["state"]["state"])
        assert states[0] == states[1]


def test_residual_replay_adds_whole_blocks_of_the_residuals():
    """With a zero ARX the HV velocity is the residual itself: consecutive samples of one
    sequence for block_steps steps, each block starting where a whole block fits."""
    zero_arx = type(ARX)(ARX.dt_s, (0.0,) * 4, (0.0,) * 4)
    seqs = (100.0 + np.arange(10.0), 200.0 + np.arange(4.0))
    human = ResidualReplayHuman(zero_arx, seqs, 3, None)
    plant = human.start(0.0, 0.0, np.random.default_rng(2))
    v = np.array([plant.advance(0.0, 30.0) for _ in range(300)]).reshape(-1, 3)
    assert np.all(np.diff(v, axis=1) == 1.0)
    starts = set(v[:, 0])
    assert starts <= {100.0 + i for i in range(8)} | {200.0, 201.0}
    assert len(starts) == 10                           # every valid start is drawn
    with pytest.raises(ValueError, match=r"block_steps = 5; expected 1 \.\. 4"):
        ResidualReplayHuman(zero_arx, seqs, 5, None)


# --- the loop ---------------------------------------------------------------------------------

@pytest.mark.parametrize("overrides", [{}, {"hv_velocity_delay_steps": 1,
                                            "reference_preview": True}])
def test_lean_loop_runs_are_the_closed_loop_runs(gps, overrides):
    """The Monte Carlo's loop gives simulate()'s run to the bit, and the row its metrics."""
    sc = Scenario.from_config("t", SCENARIO)
    loop = LoopSettings.from_params({**CONTROL, **overrides})
    human = GpSampleHuman(ARX, gps[0], lambda a, b: 0.3, 0.0)
    for name, c in controllers(gps, **overrides).items():
        trace = simulate(sc, c, human, loop, seed=4)
        lean = LeanLoop(sc, c, loop)
        row = lean.run(human, 4)
        np.testing.assert_array_equal(lean.p_av, trace.p_av_m)
        np.testing.assert_array_equal(lean.p_hv, trace.p_hv_m)
        np.testing.assert_array_equal(lean.v_hv_pad[lean.pad:], trace.v_hv_mps)
        summary = summarise(trace.to_frame(), trace.final_state(), "t", name, 2, c.settings)
        assert row["min_gap_hv"] == summary["min_gap_hv"]
        assert row["min_gap_av"] == summary["min_gap_av"]
        assert row["final_p_hv"] == summary["final_p_hv"]
        assert row["control_cost"] == pytest.approx(summary["control_cost"], rel=1e-12)
        assert row["failed_steps"] == summary["failed_steps"]
        gap = np.append(trace.to_frame()["gap_hv"], trace.final_state()["p_av"][-1]
                        - trace.final_state()["p_hv"])
        below = np.flatnonzero(gap < c.settings.gap_m)
        assert row["violation_steps"] == len(below) and row["any_violation"] == int(len(below) > 0)
        assert parse_step_ranges(row["violated_steps"]) == below.tolist()


@pytest.mark.parametrize("overrides", [
    {},
    {"hv_velocity_delay_steps": 1, "reference_preview": True},
    {"solver_options": {"daqp": {"daqp": {"iter_limit": 30}}}},    # some solves fail
    {"feasibility_tol": -1.0},                 # every plan off its bounds: every step falls back
])
def test_one_step_with_both_recorders_is_the_run_alone(gps, grid, overrides):
    """The closed loop's one step (ClosedLoop.step) of three lanes stepped together (one solver
    for the problems of every lane, the plans rolled out in one mapped call, the plants'
    arithmetic on all lanes at once), seen by both recorders at once, the trace's of every lane
    and the Monte Carlo's lean counts: each lane's trace is, to the bit (step times aside), the
    run simulate() makes alone (one lane, MpcController.solve per step), and the lean counts
    are its fallbacks and HV-slack steps, also where solves fail or plans fall back (those
    lanes go to solve())."""
    sc = Scenario.from_config("t", SCENARIO)
    loop = LoopSettings.from_params({**CONTROL, **overrides})
    seeds = [4, 11, 5]
    humans = [GpSampleHuman(ARX, gps[0], grid, 0.0),
              ResidualReplayHuman(ARX, (np.linspace(-1.0, 1.0, 30), np.full(12, 0.5)), 5, 0.0)]
    failed = 0
    for human in humans:
        for c in controllers(gps, **overrides).values():
            run = ClosedLoop(sc, c, loop, len(seeds))
            run.start(human, [np.random.default_rng(seed) for seed in seeds])
            counts = LeanCounts(len(seeds), c.settings.feasibility_tol)
            traces = [TraceRecorder(run.K, lane) for lane in range(len(seeds))]
            for k in range(run.K):
                run.step(k, (counts, *traces))
            for lane, seed in enumerate(seeds):
                alone, trace = simulate(sc, c, human, loop, seed=seed), traces[lane]
                got = trace.trace(run.state)
                for name in ("p_av_m", "v_av_mps", "a_av_mps2", "p_hv_m", "v_hv_mps",
                             "tightening_m", "slack_m", "status", "solver_status"):
                    np.testing.assert_array_equal(getattr(got, name), getattr(alone, name),
                                                  err_msg=f"{name}, seed {seed}")
                assert np.all(np.isfinite(alone.step_s[:-1]))      # each solve timed
                fallbacks = sum(s in FALLBACK_STATUSES for s in alone.status)
                assert counts.failed[lane] == fallbacks
                slack = [p.hv_slack_m > c.settings.feasibility_tol for p in plans(sc, c, human,
                                                                                 loop, seed)]
                assert counts.hv_slack[lane] == sum(slack)
                failed += fallbacks
    assert (failed > 0) == bool(overrides.get("solver_options") or "feasibility_tol" in overrides)


def plans(sc, c, human, loop, seed):
    """The plans of simulate()'s run of ``seed``, step by step (a recorder of them)."""
    class Plans:
        def __init__(self):
            self.plans = []

        def record(self, k, run):
            self.plans.append(run.lanes.plan(0))

    recorder = Plans()
    simulate(sc, c, human, loop, seed=seed, recorders=(recorder,))
    return recorder.plans


@pytest.mark.parametrize("vecdot", [True, False])
def test_lane_arithmetic_is_the_one_point_arithmetic(gps, monkeypatch, vecdot):
    """The plant's vectorised parts against their one-point references, to the bit: the GP
    mean at many points (GPPredictor.mean_one), the ARX step of many lanes (np.dot per lane);
    with numpy's vecdot and without it (numpy < 2)."""
    if not vecdot:
        monkeypatch.delattr(np, "vecdot", raising=False)
    mean = GpMean(gps[0])
    points = np.random.default_rng(5).uniform(-5.0, 40.0, (170, 2))   # more than one chunk
    at = mean.at(points[:, 0], points[:, 1])
    assert mean.chunk < len(points)
    assert all(a == gps[0].mean_one(x0, x1) for a, (x0, x1) in zip(at, points))
    lanes = ArxLanes(ARX, 5, 12.0, 14.0)
    rng = np.random.default_rng(6)
    hist, last = np.full((5, 4), 12.0), np.full((5, 4), 14.0)
    for _ in range(10):
        v_last = rng.uniform(0.0, 30.0, 5)
        last = np.column_stack([v_last, last[:, :-1]])
        want = [-np.dot(ARX.c, h) + np.dot(ARX.b, u) for h, u in zip(hist, last)]
        np.testing.assert_array_equal(lanes.arx_step(v_last), want)
        hist = np.column_stack([want, hist[:, :-1]])


def test_rows_do_not_depend_on_how_the_seeds_are_batched(gps, grid):
    sc = Scenario.from_config("t", SCENARIO)
    loop = LoopSettings.from_params(CONTROL)
    c = controllers(gps)["gpmpc"]
    human = GpSampleHuman(ARX, gps[0], grid, 0.0)
    whole, _ = run_seeds(LeanLoop(sc, c, loop), human, range(6))
    lean = LeanLoop(sc, c, loop)
    parts = pd.concat([run_seeds(lean, human, seeds)[0] for seeds in ([3, 4, 5], [0, 1, 2])])
    parts = parts.sort_values("seed").reset_index(drop=True)
    pd.testing.assert_frame_equal(whole, parts)
    assert whole["min_gap_hv"].nunique() == 6          # six different humans


def test_step_ranges_round_trip():
    steps = np.array([0, 3, 4, 5, 9, 11, 12])
    assert step_ranges(steps) == "0 3-5 9 11-12"
    assert parse_step_ranges(step_ranges(steps)) == steps.tolist()
    assert step_ranges(np.array([], dtype=int)) == "" and parse_step_ranges("") == []


# --- the command line: batches, reruns --------------------------------------------------------

def prepare_gp_sample(tmp: Path, out: str, include_noise: bool, points_per_lengthscale: float,
                      max_abs_error_mps: float) -> tuple[int, dict]:
    """``monte_carlo prepare`` of a gp_sample human from ``tmp/exact.npz``: exit code, human."""
    human = {"name": "gp_sample", "include_noise": include_noise,
             "grid": {"v_min_mps": -1.0, "v_max_mps": 36.0,
                      "points_per_lengthscale": points_per_lengthscale, "check_points": 200,
                      "check_seed": 0, "max_abs_error_mps": max_abs_error_mps}}
    code = monte_carlo.main(["prepare", "--human", json.dumps(human), "--gp-exact",
                             str(tmp / "exact.npz"), "--out-dir", str(tmp / out)])
    return code, human


def write_inputs(tmp: Path, gps) -> dict[str, str]:
    (tmp / "arx.json").write_text(json.dumps(ARX.to_json()))
    gps[0].to_npz(tmp / "exact.npz")
    gps[1].to_npz(tmp / "sparse.npz")
    code, human = prepare_gp_sample(tmp, "human", True, 3, 0.01)
    assert code == 0
    return {"human": json.dumps(human), "arx": str(tmp / "arx.json")}


def batch_args(tmp, inputs, first, count, out):
    return ["batch", "--controller", "gpmpc", "--p-def", "0.9", "--arx", inputs["arx"],
            "--gp-sparse", str(tmp / "sparse.npz"), "--plant-arx", inputs["arx"],
            "--plant-gp", str(tmp / "exact.npz"), "--human-data", str(tmp / "human/human.npz"),
            "--human", inputs["human"], "--params", json.dumps(CONTROL),
            "--scenario", json.dumps({"name": "t", **SCENARIO}), "--first-seed", str(first),
            "--count", str(count), "--out-dir", str(tmp / out)]


def test_batches_write_rows_that_any_batching_and_a_rerun_reproduce(tmp_path, gps, capsys):
    inputs = write_inputs(tmp_path, gps)
    assert monte_carlo.main(batch_args(tmp_path, inputs, 10, 4, "whole")) == 0
    assert monte_carlo.main(batch_args(tmp_path, inputs, 12, 2, "second")) == 0
    whole = (tmp_path / "whole/rows.csv").read_text().splitlines()
    second = (tmp_path / "second/rows.csv").read_text().splitlines()
    assert second[0] == whole[0] and second[1:] == whole[3:]
    record = json.loads((tmp_path / "whole/run.json").read_text())
    assert record["seeds"] == [10, 13] and record["timing"]["runs_per_s"] > 0
    assert (tmp_path / "whole/manifest.json").is_file()
    capsys.readouterr()
    assert monte_carlo.main(["rerun", "--batch", str(tmp_path / "whole"), "--seed", "12",
                             "--trace", str(tmp_path / "run12.csv")]) == 0
    out = capsys.readouterr().out
    assert whole[3] in out.splitlines() and "identical to the row" in out
    trace = pd.read_csv(tmp_path / "run12.csv")
    row = pd.read_csv(tmp_path / "whole/rows.csv").set_index("seed").loc[12]
    assert trace["gap_hv"].min() == pytest.approx(row["min_gap_hv"], rel=1e-12)
    # a tampered row is found out
    lines = (tmp_path / "whole/rows.csv").read_text().splitlines()
    lines[3] = lines[3].replace(",0,", ",7,", 1) if ",0," in lines[3] else lines[3] + "9"
    (tmp_path / "whole/rows.csv").write_text("\n".join(lines) + "\n")
    assert monte_carlo.main(["rerun", "--batch", str(tmp_path / "whole"), "--seed", "12"]) == 1


def test_prepare_refuses_a_too_coarse_std_grid(tmp_path, gps, capsys):
    gps[0].to_npz(tmp_path / "exact.npz")
    assert prepare_gp_sample(tmp_path, "h", False, 0.3, 0.001)[0] == 2
    err = capsys.readouterr().err
    assert "monte_carlo.humans.gp_sample.grid" in err and "max_abs_error_mps = 0.001" in err
    assert not (tmp_path / "h/human.npz").exists()


# --- the configuration ------------------------------------------------------------------------

@pytest.fixture
def config():
    return yaml.safe_load((ROOT / "workflow/config.yaml").read_text())


def test_cells_and_their_run_counts(config):
    cells = configured_cells(config)
    mc = config["monte_carlo"]
    preset = mc["run_presets"][mc["runs"]]
    head = [c for c in cells if c.role == "headline"]
    assert {(c.scenario, c.controller, c.human, c.p_def) for c in head} == {
        (mc["headline"]["scenario"], ctrl, mc["headline"]["human"], "0.95")
        for ctrl in ("nominal", "gpmpc", "gpmpc_conformal")}
    assert all(c.runs == preset["headline"] >= 1000 for c in head)
    for ctrl in ("gpmpc", "gpmpc_conformal"):
        sweep = sorted(float(c.p_def) for c in cells if c.human == mc["headline"]["human"]
                       and c.controller == ctrl and c.scenario == mc["headline"]["scenario"])
        assert sweep == [0.5, 0.8, 0.9, 0.95, 0.99]
    assert not [c for c in cells if c.controller == "nominal" and c.role == "p_def_sweep"]
    # issue 24: the conformal GP-MPC's stress_braking cells of gp_sample and residual_replay
    # have >= 1000 runs (its own count for role humans); the other controllers keep theirs
    stress = {(c.controller, c.human): c.runs for c in cells
              if c.scenario == "stress_braking" and c.p_def == "0.95"}
    assert stress["gpmpc_conformal", "gp_sample"] >= 1000
    assert stress["gpmpc_conformal", "residual_replay"] >= 1000
    assert stress["gpmpc", "residual_replay"] == preset["humans"]
    assert {c.controller for c in cells} == {"nominal", "gpmpc", "gpmpc_conformal"}
    assert len({(c.scenario, c.name) for c in cells}) == len(cells)
    batches = head[0].batches(300, 7)
    assert [b[1] for b in batches] == [7, 307, 607, 907] and sum(b[2] for b in batches) == 1000
    config["monte_carlo"]["runs"] = "full"
    own = mc["run_presets"]["full"].get("scenario_runs", {})    # a long scenario's own count
    assert all(c.runs == own.get(c.scenario, 10000) for c in configured_cells(config))


def schema_error(config) -> str:
    from snakemake.utils import validate

    with pytest.raises(Exception) as err:
        validate(config, str(ROOT / "workflow/schemas/config.schema.yaml"))
    return str(err.value)


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda mc: mc["humans"].update(angry_driver={}),
     ["'angry_driver' is not one of ['gp_sample', 'residual_replay', 'other_driver', ",
      "['monte_carlo']['humans']"]),
    (lambda mc: mc["headline"].update(human="angry_driver"),
     ["is not one of", "['monte_carlo']['headline']['human']"]),
    (lambda mc: mc["p_def_sweep"].append(1.0),
     ["1.0 is greater than or equal to the maximum of 1", "['monte_carlo']['p_def_sweep'][5]"]),
    (lambda mc: mc["p_def_sweep"].append(0.3),
     ["0.3 is less than the minimum of 0.5", "['monte_carlo']['p_def_sweep'][5]"]),
    (lambda mc: mc["run_presets"]["default"].update(headline=0),
     ["0 is less than the minimum of 1", "['monte_carlo']['run_presets']['default']['headline']"]),
    (lambda mc: mc.update(batch_size=0), ["0 is less than the minimum of 1",
                                          "['monte_carlo']['batch_size']"]),
])
def test_bad_monte_carlo_config_is_refused_naming_the_key_and_range(config, edit, expected):
    edit(config["monte_carlo"])
    message = schema_error(config)
    for text in expected:
        assert text in message


def test_block_longer_than_the_residual_logs_is_refused(config, tmp_path):
    """At parse time, against the test logs' lengths at each variant's ARX sample time."""
    from conftest import synthetic_log
    from mixedplatoon.data.logs import write_log

    t = np.arange(0.0, 30.0, 0.1)                     # 300 samples, 29.9 s
    for log_id in config["dataset"]["test"]:
        write_log(synthetic_log(log_id, np.full(t.size, 10.0), np.full(t.size, 9.0)),
                  tmp_path / f"{log_id}.csv")
    # reference: published scoring on the raw samples, 300 - 2; consistent: 0.25 s, 119
    config["monte_carlo"]["humans"]["residual_replay"]["block_steps"] = 119
    mc_cells.check_config(config, tmp_path)
    config["monte_carlo"]["humans"]["residual_replay"]["block_steps"] = 120
    with pytest.raises(ValueError, match=r"monte_carlo\.humans\.residual_replay\.block_steps = "
                                         r"120: expected 1 \.\. 119 .*'consistent'"):
        mc_cells.check_config(config, tmp_path)


def test_other_driver_needs_its_splits_and_the_headline_its_lists(config):
    splits = ["lodo_YN", "only_YN", "lodo_RZ"]
    mc_cells.check_config(config, None, splits)
    with pytest.raises(ValueError, match=r"other_driver\.drivers\.g1 = 'YN' needs data "
                                         r"split 'only_YN'"):
        mc_cells.check_config(config, None, ["lodo_YN"])
    other = copy.deepcopy(config)
    other["dataset"]["name"] = "mystudy"           # no driver named for it: not run
    mc_cells.check_config(other, None, [])
    assert "other_driver" not in {c.human for c in configured_cells(other)}
    bad = copy.deepcopy(config)
    bad["monte_carlo"]["headline"]["scenario"] = "five_av_hard_braking"
    with pytest.raises(ValueError, match=r"monte_carlo\.headline\.scenario"):
        mc_cells.check_config(bad, None, splits)
    bad = copy.deepcopy(config)
    bad["monte_carlo"]["p_def_sweep"].append(0.950)
    with pytest.raises(ValueError, match="names a p_def twice"):
        mc_cells.check_config(bad, None, splits)
    bad = copy.deepcopy(config)
    bad["monte_carlo"]["scenarios"].append("nowhere")
    last = len(bad["monte_carlo"]["scenarios"]) - 1
    with pytest.raises(ValueError, match=rf"monte_carlo\.scenarios\[{last}\]: 'nowhere'"):
        mc_cells.check_config(bad, None, splits)


def test_a_sumo_that_cannot_start_is_a_message_not_a_traceback(monkeypatch, capsys, tmp_path):
    def refuse(args):
        raise SumoStartError("netconvert exited with 1: unknown option")
    monkeypatch.setattr(monte_carlo, "prepare", refuse)
    assert monte_carlo.main(["prepare", "--human", "{}", "--out-dir", str(tmp_path)]) == 2
    assert capsys.readouterr().err == "monte_carlo: netconvert exited with 1: unknown option\n"
