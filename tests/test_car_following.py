"""Car-following baselines (issue 23): the IDM and Gipps formulas against hand-computed values,
their simulation, the calibration, G1's spacing convention and the record's reader."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import ROOT
from mixedplatoon.core.config import load_config, stage_params
from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.data.logs import COLUMNS, DriverLog
from mixedplatoon.models.car_following import (
    GippsParameters,
    IdmParameters,
    gipps_velocity,
    idm_acceleration,
    simulate_gipps,
    simulate_idm,
)
from mixedplatoon.models.car_following_fit import (
    G1_STANDSTILL_SPACINGS_M,
    CarFollowingError,
    CarFollowingSettings,
    fit_model,
    fit_models,
    read_car_following,
    simulate,
    spacing_convention,
)

IDM = IdmParameters(v0_mps=30.0, time_headway_s=1.5, s0_m=2.0, a_max_mps2=1.0, b_comf_mps2=1.5)
GIPPS = GippsParameters(a_max_mps2=2.0, b_mps2=3.0, b_lead_mps2=3.0, v_desired_mps=30.0, s0_m=2.0)


def settings(**changes) -> CarFollowingSettings:
    params = stage_params(load_config(ROOT / "workflow/config.yaml"), "consistent",
                          "car_following")
    params.update(changes)
    return CarFollowingSettings.from_params(params)


# --- the formulas, by hand ------------------------------------------------------------------

def test_idm_acceleration_closing_in_by_hand():
    # v = 20, v_lead = 15, s = 30: s* = 2 + 20 * 1.5 + 20 * 5 / (2 sqrt(1 * 1.5)) = 72.8248
    desired = 2.0 + 30.0 + 100.0 / (2.0 * math.sqrt(1.5))
    expected = 1.0 * (1.0 - (20.0 / 30.0) ** 4 - (desired / 30.0) ** 2)
    assert desired == pytest.approx(72.82483, abs=1e-5)
    assert expected == pytest.approx(-5.090259, abs=1e-6)
    assert float(idm_acceleration(20.0, 15.0, 30.0, IDM)) == pytest.approx(expected, rel=1e-12)


def test_idm_acceleration_falling_back_keeps_the_jam_distance_by_hand():
    # v = 10, v_lead = 20: v T + v dv / (2 sqrt(a b)) = 15 - 40.82 < 0, so s* = s0 = 2
    expected = 1.0 - (10.0 / 30.0) ** 4 - (2.0 / 25.0) ** 2
    assert float(idm_acceleration(10.0, 20.0, 25.0, IDM)) == pytest.approx(expected, rel=1e-12)
    assert expected == pytest.approx(0.981255, abs=1e-6)


def test_idm_refuses_a_collision():
    with pytest.raises(ValueError, match="net gap"):
        idm_acceleration(10.0, 10.0, 0.0, IDM)


def test_gipps_free_road_branch_by_hand():
    # v = v_lead = 20, s = 30, tau = 0.5: free 20 + 2.5 * 2 * 0.5 (1 - 2/3) sqrt(0.025 + 2/3)
    # = 20.69305; safe -1.5 + sqrt(2.25 + 3 (56 - 10 + 400/3)) = 21.7433: the free one wins
    free = 20.0 + 2.5 * 2.0 * 0.5 * (1.0 / 3.0) * math.sqrt(0.025 + 2.0 / 3.0)
    assert free == pytest.approx(20.693054, abs=1e-6)
    assert float(gipps_velocity(20.0, 20.0, 30.0, GIPPS, 0.5)) == pytest.approx(free, rel=1e-12)


def test_gipps_safe_branch_by_hand():
    # s = 10: radicand 2.25 + 3 (2 * 8 - 10 + 400/3) = 420.25 = 20.5^2, safe = -1.5 + 20.5 = 19
    assert float(gipps_velocity(20.0, 20.0, 10.0, GIPPS, 0.5)) == pytest.approx(19.0, abs=1e-12)


def test_gipps_never_reverses():
    assert float(gipps_velocity(5.0, 0.0, 0.5, GIPPS, 0.5)) == 0.0


# --- simulation -----------------------------------------------------------------------------

def test_idm_settles_at_its_equilibrium_spacing_behind_a_steady_leader():
    t = np.arange(0.0, 400.0, 0.1)
    trace = simulate_idm(60.0 + 10.0 * t, np.full_like(t, 10.0), 0.0, 10.0, IDM, 0.1, 4.5)
    # s_e = (s0 + v T) / sqrt(1 - (v / v0)^4), plus the leader's length
    expected = (2.0 + 15.0) / math.sqrt(1.0 - (10.0 / 30.0) ** 4) + 4.5
    assert (60.0 + 10.0 * t[-1]) - trace.p_m[-1, 0] == pytest.approx(expected, abs=1e-6)
    assert trace.v_mps[-1, 0] == pytest.approx(10.0, abs=1e-9)


def test_idm_ballistic_step_stops_the_follower_where_it_reaches_zero():
    fast = IdmParameters(v0_mps=1.0, time_headway_s=1.0, s0_m=2.0, a_max_mps2=5.0,
                         b_comf_mps2=1.0)
    trace = simulate_idm([1e6, 1e6], [0.0, 0.0], 0.0, 2.0, fast, 0.1, 4.5)
    acc = float(idm_acceleration(2.0, 0.0, 1e6 - 4.5, fast))     # about -75 m/s^2
    assert trace.v_mps[1, 0] == 0.0
    assert trace.p_m[1, 0] == pytest.approx(2.0**2 / (2.0 * -acc), rel=1e-12)


def test_gipps_settles_at_its_equilibrium_spacing():
    tau = 0.5
    t = tau * np.arange(2000)
    trace = simulate_gipps(60.0 + 10.0 * t, np.full_like(t, 10.0), 0.0, 10.0,
                           dataclasses_replace(GIPPS, v_desired_mps=60.0), tau, 4.5)
    # b = b_hat: 2 v tau = 2 (s - s0) - v tau, so s = s0 + 1.5 v tau = 9.5 m net
    assert (60.0 + 10.0 * t[-1]) - trace.p_m[-1, 0] == pytest.approx(9.5 + 4.5, abs=1e-6)


def dataclasses_replace(record, **changes):
    import dataclasses

    return dataclasses.replace(record, **changes)


# --- calibration ----------------------------------------------------------------------------

def idm_log(log_id: str, params: IdmParameters, duration_s: float = 60.0) -> DriverLog:
    """A log whose HV is the IDM ``params`` behind a leader that speeds up and slows down."""
    t = np.arange(0.0, duration_s + 1e-9, 0.1)
    v_lead = 12.0 + 4.0 * np.sin(2 * np.pi * t / 20.0)
    p_lead = 100.0 + 30.0 + np.concatenate([[0.0], np.cumsum(0.1 * 0.5 * (v_lead[1:]
                                                                        + v_lead[:-1]))])
    trace = simulate_idm(p_lead, v_lead, 100.0, 12.0, params, 0.1, 4.5)
    columns = {c: np.zeros_like(t) for c in COLUMNS}
    columns.update(t_s=t, v_av2=v_lead, p_av2=p_lead, v_av1=v_lead, p_av1=p_lead + 20.0,
                   v_hv=trace.v_mps[:, 0], p_hv=trace.p_m[:, 0])
    return DriverLog(log_id, columns)


def test_a_fitted_idm_improves_on_its_start_and_recovers_the_parameters():
    truth = IdmParameters(v0_mps=25.0, time_headway_s=1.2, s0_m=3.0, a_max_mps2=1.5,
                          b_comf_mps2=2.0)
    base = settings()
    start = {"v0_mps": 35.0, "time_headway_s": 2.0, "s0_m": 6.0, "a_max_mps2": 0.8,
             "b_comf_mps2": 1.0}
    one_start = CarFollowingSettings(**{**base.__dict__,
                                        "starts": {"idm": [start], "gipps": []}})
    fit = fit_model("idm", [idm_log("1_AA", truth)], one_start)
    run = fit["starts"][0]
    assert run["start_rmse_spacing_m"] > 1.0
    assert fit["rmse_spacing_m"] < 1e-3 * run["start_rmse_spacing_m"]
    for name in ("time_headway_s", "s0_m"):
        assert fit["parameters"][name] == pytest.approx(getattr(truth, name), rel=1e-2)


def test_simulated_idm_is_the_formula_step_by_step():
    """The lean kernel of simulate_idm gives the very numbers of idm_acceleration's formula
    stepped ballistically, lane by lane (a lane that brakes to a stop included)."""
    rng = np.random.default_rng(3)
    lanes, steps, dt = 5, 400, 0.1
    v_lead = np.clip(10.0 + np.cumsum(rng.normal(0.0, 0.4, (steps, lanes)), axis=0), 0.0, None)
    p_lead = 30.0 + np.cumsum(v_lead, axis=0) * dt
    v_lead[:, 4], p_lead[:, 4] = 0.0, 60.0          # a fast follower behind a stopped leader
    p = IdmParameters(*(rng.uniform(lo, hi, lanes) for lo, hi in
                        ((20, 40), (0.5, 2), (1, 5), (0.5, 3), (0.5, 6))))
    v0 = np.array([0.0, 5.0, 10.0, 20.0, 25.0])
    trace = simulate_idm(p_lead, v_lead, 0.0, v0, p, dt, 4.5, 0.01)
    pos, vel = np.zeros(lanes), v0.copy()
    stopped = False
    for i in range(steps - 1):
        acc = idm_acceleration(vel, v_lead[i], np.maximum(p_lead[i] - pos - 4.5, 0.01), p)
        new_v = vel + acc * dt
        moved = np.where(new_v < 0.0, vel**2 / (2.0 * np.where(new_v < 0.0, -acc, 1.0)),
                         vel * dt + 0.5 * acc * dt**2)
        stopped |= bool((new_v < 0.0).any())
        pos, vel = pos + moved, np.maximum(new_v, 0.0)
        assert np.array_equal(trace.p_m[i + 1], pos) and np.array_equal(trace.v_mps[i + 1], vel)
    assert stopped


@pytest.mark.parametrize("model", ["idm", "gipps"])
def test_fits_side_by_side_are_the_fits_one_by_one_alone(model):
    """fit_models runs every start of every group in one simulation a round; each run's result
    is bit for bit a plain least_squares on separately simulated residuals and Jacobian."""
    from scipy.optimize import least_squares

    truth = IdmParameters(v0_mps=25.0, time_headway_s=1.2, s0_m=3.0, a_max_mps2=1.5,
                          b_comf_mps2=2.0)
    base = settings(max_nfev=6)
    groups = [[idm_log("1_AA", truth, 40.0), idm_log("2_AA", truth, 25.0)],
              [idm_log("1_BB", truth, 30.0)]]
    fits = fit_models(model, groups, base)
    assert [fit["logs"] for fit in fits] == [["1_AA", "2_AA"], ["1_BB"]]
    names = list(fits[0]["starts"][0]["fitted"])
    low = np.array([base.bounds[model][n][0] for n in names])
    span = np.array([base.bounds[model][n][1] for n in names]) - low
    for logs, fit in zip(groups, fits):
        scale = 1.0 / np.sqrt(sum(len(log["t_s"]) for log in logs))

        def fun(u, logs=logs, scale=scale):
            params = base.parameters(model, dict(zip(names, low + u * span)))
            return np.concatenate([p - log["p_hv"] for (p, _), log in
                                   zip(simulate(model, params, logs, base), logs)]) * scale

        def jac(u):
            h = np.where(u + 1e-4 <= 1.0, 1e-4, -1e-4)
            return np.column_stack([fun(u + np.eye(len(u))[j] * h[j]) - fun(u)
                                    for j in range(len(u))]) / h

        for start, run in zip(base.starts[model], fit["starts"]):
            u0 = (np.array([start[k] for k in names]) - low) / span
            alone = least_squares(fun, u0, jac=jac, bounds=(0.0, 1.0), method="trf",
                                  max_nfev=base.max_nfev, x_scale=1.0)
            assert run["nfev"] == alone.nfev
            assert list(run["fitted"].values()) == list(map(float, low + alone.x * span))


def test_settings_refuse_a_start_outside_its_box():
    params = stage_params(load_config(ROOT / "workflow/config.yaml"), "consistent",
                          "car_following")
    params["idm"]["starts"][0]["s0_m"] = 99.0
    with pytest.raises(CarFollowingError, match=r"idm\.starts\[0\]\.s0_m"):
        CarFollowingSettings.from_params(params)


# --- G1's spacing convention ------------------------------------------------------------------

def test_g1_positions_are_one_reference_point_per_vehicle(g1_mat):
    from mixedplatoon.data.ingest import logs_from_mat

    logs = {log.log_id: log for log in logs_from_mat(g1_mat)}
    convention = spacing_convention(logs, settings())
    assert len(convention["first_sample"]) == 9
    for log_id, first in convention["first_sample"].items():
        # everyone at rest, spaced exactly as the simulator spawns them: a spacing, not a gap
        assert first["max_abs_v_mps"] == 0.0, log_id
        assert (first["av1_av2_m"], first["av2_hv_m"]) == pytest.approx(
            G1_STANDSTILL_SPACINGS_M, abs=1e-9), log_id
    # no logged spacing is shorter than a car: the configured length leaves a positive gap
    assert convention["smallest_spacing_m"] == pytest.approx(4.88, abs=0.005)
    assert convention["smallest_spacing_log"] == "3_RZ"
    assert convention["smallest_spacing_m"] > settings().vehicle_length_m


# --- the record ------------------------------------------------------------------------------

def test_reader_returns_the_records_and_names_what_is_missing(tmp_path):
    path = tmp_path / "car_following.json"
    path.write_text(json.dumps({
        "pooled": {"idm": IDM.__dict__, "gipps": GIPPS.__dict__},
        "per_driver": {"YN": {"idm": {**IDM.__dict__, "s0_m": 4.0}, "gipps": GIPPS.__dict__}},
    }))
    assert read_car_following(path, "idm") == IDM
    assert read_car_following(path, "gipps") == GIPPS
    assert read_car_following(path, "idm", "YN").s0_m == 4.0
    with pytest.raises(CarFollowingError, match="no 'idm' fit for 'ZH'"):
        read_car_following(path, "idm", "ZH")
    with pytest.raises(CarFollowingError, match="not found"):
        read_car_following(tmp_path / "missing.json", "idm")


# --- the summary ------------------------------------------------------------------------------

def test_summary_says_where_the_correction_is_worth_more_and_whether_the_idm_transfers(tmp_path):
    import pandas as pd

    from mixedplatoon.report.report_models import car_following_section
    from mixedplatoon.studies.generalisation import car_following_findings

    vdir = tmp_path / "v"
    for sub in ("identify", "tables", "generalisation"):
        (vdir / sub).mkdir(parents=True)
    fit = {"rmse_spacing_m": 8.0, "rmse_velocity_mps": 1.8, "at_bounds": ["s0_m"]}
    (vdir / "identify/car_following.json").write_text(json.dumps({
        "pooled": {"idm": IDM.__dict__, "gipps": GIPPS.__dict__},
        "fit": {"pooled": {"idm": fit, "gipps": fit}}, "spacing": {"vehicle_length_m": 4.5}}))
    pd.DataFrame({"model": ["idm"], "dataset": ["mean"], "rmse_m": [12.0]}).to_csv(
        vdir / "tables/spacing_rmse.csv", index=False)
    summary = pd.DataFrame([
        {"split": "paper", "held_out": "1_RZ 2_YN", "arx": 2.0, "gp_arx": 1.2, "idm": 1.6,
         "gipps": 1.7, "idm_gp": 0.8},
        {"split": "lodo_YN", "held_out": "YN", "arx": 2.5, "gp_arx": 1.5, "idm": 2.6,
         "gipps": 2.7, "idm_gp": 1.6}])
    (vdir / "generalisation/findings.json").write_text(
        json.dumps({"car_following": car_following_findings(summary)}))
    text = car_following_section(VariantLayout(vdir))
    assert "s0_m | 2 (at its bound)" in text
    assert ("takes 40.0 % off the ARX's mean RMSE (2.0000 -> 1.2000 m/s) and 50.0 % off the "
            "IDM's (1.6000 -> 0.8000 m/s) in split `paper`: it is worth more on the IDM") in text
    assert ("mean test RMSE IDM 2.6000 m/s, +62.5 % over `paper`, ARX 2.5000 m/s, +25.0 % "
            "over `paper`") in text
    assert "the IDM is below the ARX in 0 of 1: it does not transfer better" in text
