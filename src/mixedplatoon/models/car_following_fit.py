"""IDM and Gipps along the driver logs: simulation from the logged initial state, calibration
on the spacing, the ``identify/car_following.json`` record and its reader (issue 23).

**Spacing convention of G1** (:func:`spacing_convention`; ``tests/test_car_following.py``
checks it on the logs): every vehicle's logged position is one reference point of that
vehicle, the same on all of them, so a position difference is a spacing (front to front), not
a net gap. At the first sample of every log all three vehicles stand still exactly 20.00 m
(AV 1 - AV 2) and 40.00 m (AV 2 - HV) apart: the simulator's spawn spacings. G1 records no
vehicle length; the smallest logged AV 2 - HV spacing (4.88 m, log 3_RZ) bounds it (the logs
hold no collision). The models take the net gap ``p_av2 - p_hv - vehicle_length_m`` with
``vehicle_length_m`` a parameter (4.5 m by default, a mid-size car, below that bound).

**Simulation** (:func:`simulate`): the HV starts from its logged position and velocity at the
log's first sample and follows the logged AV 2 (its leader): the leader's logged position and
velocity, linearly interpolated onto the model's grid (IDM: step ``idm.dt_s``, ballistic;
Gipps: step ``gipps.tau_s``, its reaction time; :mod:`mixedplatoon.models.car_following`), and the
HV's simulated position and velocity linearly interpolated back at the times asked for.

**Calibration** (:func:`fit_model`): ``scipy.optimize.least_squares`` (trust-region
reflective, bounded) on the residuals ``p_hv,sim(t_j) - p_hv,log(t_j)`` (= the spacing error,
the leader being the log's) at every logged sample of the logs fitted, divided by the square
root of their number, so the cost is half the squared spacing RMSE. The parameters are scaled
to [0, 1] over their box; the Jacobian is a forward difference computed in one batched
simulation (every perturbed parameter set a lane), asked for with the point's own
residuals. Every start of the configured list runs; the lowest cost is kept. Fits are pooled
over the training logs and per driver (a driver's training logs). The simulation's cost is
numpy's per-step overhead, not its lanes, so every start of every fit runs side by side
(:func:`fit_models`, :mod:`mixedplatoon.core.lockstep`): one simulation a round for all their
requests, each run getting the numbers it would get alone (lanes are computed independently).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from mixedplatoon.core.lockstep import Lockstep
from mixedplatoon.data.logs import DriverLog
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.car_following import (
    GippsParameters,
    IdmParameters,
    simulate_gipps,
    simulate_idm,
)
from mixedplatoon.models.scoring import ScoredLog, scored_log

#: The models, their parameter records and the fields calibrated (the others are fixed).
MODELS = ("idm", "gipps")
RECORDS = {"idm": IdmParameters, "gipps": GippsParameters}
FITTED = {
    "idm": ("v0_mps", "time_headway_s", "s0_m", "a_max_mps2", "b_comf_mps2"),
    "gipps": ("a_max_mps2", "b_mps2", "b_lead_mps2", "v_desired_mps", "s0_m"),
}
#: Spawn spacings of G1 at standstill (m): AV 1 - AV 2 and AV 2 - HV at every log's first row.
G1_STANDSTILL_SPACINGS_M = (20.0, 40.0)


class CarFollowingError(ValueError):
    """Settings or a record of the car-following models that cannot be used."""


@dataclasses.dataclass(frozen=True)
class CarFollowingSettings:
    """The ``car_following`` stage parameters (``workflow/config.yaml``).

    Attributes
    ----------
    vehicle_length_m : float
        the leader's length in the net gap (m).
    min_gap_m : float
        floor of the IDM's net gap (m).
    idm_dt_s, gipps_tau_s : float
        the IDM's ballistic step and the Gipps reaction time = update step (s).
    idm_delta : float
        the IDM's acceleration exponent (fixed).
    bounds : dict
        model -> field -> (low, high), the calibrated fields' boxes.
    starts : dict
        model -> list of field -> value, the deterministic starts (inside the boxes).
    max_nfev : int
        function evaluations per least-squares run.
    """

    vehicle_length_m: float
    min_gap_m: float
    idm_dt_s: float
    gipps_tau_s: float
    idm_delta: float
    bounds: dict
    starts: dict
    max_nfev: int

    @classmethod
    def from_params(cls, params: Mapping) -> CarFollowingSettings:
        """The settings of the stage's mapping; a missing key, a start outside its box or a
        box with low >= high is refused, naming the key."""
        try:
            idm, gipps = params["idm"], params["gipps"]
            settings = cls(float(params["vehicle_length_m"]), float(params["min_gap_m"]),
                           float(idm["dt_s"]), float(gipps["tau_s"]), float(idm["delta"]),
                           {"idm": dict(idm["bounds"]), "gipps": dict(gipps["bounds"])},
                           {"idm": list(idm["starts"]), "gipps": list(gipps["starts"])},
                           int(params["max_nfev"]))
        except KeyError as err:
            raise CarFollowingError(f"car_following params: missing key {err}") from None
        for model in MODELS:
            for name in FITTED[model]:
                box = settings.bounds[model].get(name)
                if box is None or not float(box[0]) < float(box[1]):
                    raise CarFollowingError(f"car_following.{model}.bounds.{name}: {box!r}; "
                                            "expected [low, high] with low < high")
            for i, start in enumerate(settings.starts[model]):
                if set(start) != set(FITTED[model]):
                    raise CarFollowingError(f"car_following.{model}.starts[{i}]: keys "
                                            f"{sorted(start)}; expected {sorted(FITTED[model])}")
                for name, value in start.items():
                    low, high = settings.bounds[model][name]
                    if not low <= value <= high:
                        raise CarFollowingError(
                            f"car_following.{model}.starts[{i}].{name}: {value} outside its "
                            f"box [{low}, {high}]")
            if not settings.starts[model]:
                raise CarFollowingError(f"car_following.{model}.starts: expected at least one")
        if min(settings.vehicle_length_m, settings.min_gap_m, settings.idm_dt_s,
               settings.gipps_tau_s, settings.max_nfev) <= 0:
            raise CarFollowingError("car_following: vehicle_length_m, min_gap_m, idm.dt_s, "
                                    "gipps.tau_s and max_nfev must be > 0")
        return settings

    def step_s(self, model: str) -> float:
        return self.idm_dt_s if model == "idm" else self.gipps_tau_s

    def parameters(self, model: str, values: Mapping[str, object]):
        """The model's parameter record from the calibrated fields' values (arrays allowed)."""
        extra = {"delta": self.idm_delta} if model == "idm" else {}
        return RECORDS[model](**{name: values[name] for name in FITTED[model]}, **extra)


def driver_of(log_id: str) -> str:
    """The driver of a log id ``<S>_<driver>``."""
    return log_id.partition("_")[2]


@dataclasses.dataclass(frozen=True)
class LeaderGrid:
    """Logs prepared for a model: the leader on the model's grid (one lane per log, held at its
    last value past a log's end), the HV's initial state, and each log's times (s, from its
    first sample) at which the simulation is read."""

    log_ids: tuple[str, ...]
    step_s: float
    p_lead_m: np.ndarray
    v_lead_mps: np.ndarray
    p0_m: np.ndarray
    v0_mps: np.ndarray


def leader_grid(logs: Sequence[DriverLog], step_s: float) -> LeaderGrid:
    """The logs' leader (AV 2) on a grid of ``step_s`` from each log's first sample, covering
    the longest log."""
    spans = [log["t_s"][-1] - log["t_s"][0] for log in logs]
    grid = step_s * np.arange(int(np.ceil(max(spans) / step_s + 1e-9)) + 1)
    p_lead = np.column_stack([np.interp(grid, log["t_s"] - log["t_s"][0], log["p_av2"])
                              for log in logs])
    v_lead = np.column_stack([np.interp(grid, log["t_s"] - log["t_s"][0], log["v_av2"])
                              for log in logs])
    return LeaderGrid(tuple(log.log_id for log in logs), float(step_s), p_lead, v_lead,
                      np.array([log["p_hv"][0] for log in logs]),
                      np.array([log["v_hv"][0] for log in logs]))


def simulate_grid(model: str, grid: LeaderGrid, params, settings: CarFollowingSettings,
                  repeat: int = 1):
    """The model along every log of ``grid``; with ``repeat`` > 1 the logs' lanes are repeated
    that many times (lane ``r * n_logs + i`` is log i), one parameter set per block."""
    tile = (1, repeat)
    p_lead, v_lead = np.tile(grid.p_lead_m, tile), np.tile(grid.v_lead_mps, tile)
    p0, v0 = np.tile(grid.p0_m, repeat), np.tile(grid.v0_mps, repeat)
    if model == "idm":
        return simulate_idm(p_lead, v_lead, p0, v0, params, grid.step_s,
                            settings.vehicle_length_m, settings.min_gap_m)
    if model == "gipps":
        return simulate_gipps(p_lead, v_lead, p0, v0, params, grid.step_s,
                              settings.vehicle_length_m)
    raise CarFollowingError(f"car-following model {model!r}: expected one of {MODELS}")


def at_times(trace_column: np.ndarray, step_s: float, times_s: np.ndarray) -> np.ndarray:
    """A simulated column (grid of ``step_s``) linearly interpolated at ``times_s``."""
    return np.interp(times_s, step_s * np.arange(len(trace_column)), trace_column)


def simulate(model: str, params, logs: Sequence[DriverLog], settings: CarFollowingSettings,
             times_s: Sequence[np.ndarray] | None = None
             ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The simulated HV ``(position m, velocity m/s)`` of each log at ``times_s`` (one array
    per log, s from its first sample; default: the log's own samples)."""
    grid = leader_grid(logs, settings.step_s(model))
    trace = simulate_grid(model, grid, params, settings)
    if times_s is None:
        times_s = [log["t_s"] - log["t_s"][0] for log in logs]
    return [(at_times(trace.p_m[:, i], grid.step_s, t), at_times(trace.v_mps[:, i],
                                                                    grid.step_s, t))
            for i, t in enumerate(times_s)]


# --- calibration -------------------------------------------------------------------------------

class _SpacingObjective:
    """Residuals of one start's least-squares run and their forward-difference Jacobian in the
    box-scaled parameters. A residual request goes to ``evaluate(objective, u_sets)`` (one
    batched simulation, :func:`_evaluate_together`). ``fun`` asks for the Jacobian's parameter
    sets as well (the simulation's cost is per step, not per lane) and keeps them, so the
    ``jac`` that follows at the same point costs nothing: the numbers are those of separate
    calls, every lane being computed on its own. ``n_evaluations`` counts the parameter sets
    the run asked for (``fun`` 1, ``jac`` 1 + fields), not those simulated ahead."""

    STEP = 1e-4                 # forward-difference step, in units of each box

    def __init__(self, model: str, logs: Sequence[DriverLog], settings: CarFollowingSettings,
                 evaluate):
        self.model, self.settings, self.evaluate = model, settings, evaluate
        self.names = FITTED[model]
        self.low = np.array([settings.bounds[model][n][0] for n in self.names], dtype=float)
        self.high = np.array([settings.bounds[model][n][1] for n in self.names], dtype=float)
        self.grid = leader_grid(logs, settings.step_s(model))
        self.times = [log["t_s"] - log["t_s"][0] for log in logs]
        self.p_hv = [log["p_hv"] for log in logs]
        self.scale = 1.0 / np.sqrt(sum(len(t) for t in self.times))
        self.n_evaluations = 0
        self._kept: tuple[bytes, np.ndarray] | None = None

    def values(self, u: np.ndarray) -> np.ndarray:
        """Parameter values (box units) of scaled ``u`` (n,) or (n, sets)."""
        return self.low[:, None] + np.atleast_2d(u.T).T * (self.high - self.low)[:, None]

    def residuals_of(self, trace_p_m: np.ndarray, sets: int) -> np.ndarray:
        """Residuals (n_samples, sets) from the simulated positions of ``sets`` blocks of this
        objective's logs (columns ``s * n_logs + i``)."""
        n_logs = len(self.times)
        return np.column_stack([
            np.concatenate([at_times(trace_p_m[:, s * n_logs + i], self.grid.step_s, t) - p
                            for i, (t, p) in enumerate(zip(self.times, self.p_hv))])
            * self.scale for s in range(sets)])

    def _steps(self, u: np.ndarray) -> np.ndarray:
        return np.where(u + self.STEP <= 1.0, self.STEP, -self.STEP)

    def _point_and_jacobian_sets(self, u: np.ndarray) -> np.ndarray:
        """Residuals (n_samples, 1 + n) at ``u`` and its forward-difference points (kept)."""
        key = np.asarray(u, dtype=float).tobytes()
        if self._kept is None or self._kept[0] != key:
            h = self._steps(u)
            sets = np.column_stack([u] + [u + np.eye(len(u))[j] * h[j] for j in range(len(u))])
            self._kept = (key, self.evaluate(self, sets))
        return self._kept[1]

    def fun(self, u: np.ndarray) -> np.ndarray:
        self.n_evaluations += 1
        return self._point_and_jacobian_sets(u)[:, 0].copy()

    def jac(self, u: np.ndarray) -> np.ndarray:
        self.n_evaluations += 1 + len(u)
        r = self._point_and_jacobian_sets(u)
        return (r[:, 1:] - r[:, :1]) / self._steps(u)


def _evaluate_together(requests: Sequence[tuple[_SpacingObjective, np.ndarray]]
                       ) -> list[np.ndarray]:
    """The residuals of several objectives' parameter sets (same model) in one simulation: the
    lanes of every request side by side, the leader grids padded to the longest with their last
    row (rows past an objective's own grid are never read)."""
    first = requests[0][0]
    rows = max(len(obj.grid.p_lead_m) for obj, _ in requests)

    def padded(a: np.ndarray, sets: int) -> np.ndarray:
        return np.pad(np.tile(a, (1, sets)), ((0, rows - len(a)), (0, 0)), mode="edge")

    lead_p = np.hstack([padded(o.grid.p_lead_m, u.shape[1]) for o, u in requests])
    lead_v = np.hstack([padded(o.grid.v_lead_mps, u.shape[1]) for o, u in requests])
    p0 = np.concatenate([np.tile(o.grid.p0_m, u.shape[1]) for o, u in requests])
    v0 = np.concatenate([np.tile(o.grid.v0_mps, u.shape[1]) for o, u in requests])
    values = np.hstack([np.repeat(o.values(u), len(o.times), axis=1) for o, u in requests])
    params = first.settings.parameters(first.model, dict(zip(first.names, values)))
    grid = LeaderGrid((), first.grid.step_s, lead_p, lead_v, p0, v0)
    trace = simulate_grid(first.model, grid, params, first.settings)
    out, lane = [], 0
    for obj, u in requests:
        width = u.shape[1] * len(obj.times)
        out.append(obj.residuals_of(trace.p_m[:, lane:lane + width], u.shape[1]))
        lane += width
    return out


def fit_models(model: str, log_groups: Sequence[Sequence[DriverLog]],
               settings: CarFollowingSettings) -> list[dict]:
    """:func:`fit_model` of each group of logs, every group's starts run side by side
    (:class:`mixedplatoon.core.lockstep.Lockstep`, one simulation per round for all of them); the
    same records as one fit after the other."""
    lockstep = Lockstep(_evaluate_together)
    runs, tasks = [], []
    for group in log_groups:
        for start in settings.starts[model]:
            objective = _SpacingObjective(model, group, settings,
                                          lockstep.evaluator(len(tasks)))
            runs.append((group, objective))
            tasks.append(lambda o=objective, s=start: _least_squares_run(o, s))
    results = lockstep.run(tasks)
    fits, n_starts = [], len(settings.starts[model])
    for g, group in enumerate(log_groups):
        own = range(g * n_starts, (g + 1) * n_starts)
        fits.append(_best_fit(model, group, settings, [results[i] for i in own],
                              sum(runs[i][1].n_evaluations for i in own)))
    return fits


def _least_squares_run(objective: _SpacingObjective, start: Mapping[str, float]) -> dict:
    """One start's least-squares run: its record in :func:`fit_model`'s ``starts``."""
    span = objective.high - objective.low
    u0 = (np.array([start[n] for n in objective.names], dtype=float) - objective.low) / span
    r0 = objective.fun(u0)
    result = least_squares(objective.fun, u0, jac=objective.jac, bounds=(0.0, 1.0),
                           method="trf", max_nfev=objective.settings.max_nfev, x_scale=1.0)
    values = objective.values(result.x)[:, 0]
    return {"start": dict(start), "start_rmse_spacing_m": float(np.sqrt(np.sum(r0**2))),
            "fitted": dict(zip(objective.names, map(float, values))),
            "rmse_spacing_m": float(np.sqrt(2.0 * result.cost)),
            "cost": float(result.cost), "nfev": int(result.nfev), "status": int(result.status)}


def fit_model(model: str, logs: Sequence[DriverLog], settings: CarFollowingSettings) -> dict:
    """Calibrate ``model`` on ``logs`` from every configured start (module docstring).

    Returns
    -------
    dict
        ``parameters`` (the best start's, every field of the record), ``rmse_spacing_m`` and
        ``rmse_velocity_mps`` on the logs fitted, ``at_bounds`` (the fitted fields on an edge of
        their box), ``cost`` (half the squared spacing RMSE),
        ``best_start``, ``n_evaluations`` (parameter sets the runs asked for), ``logs`` and
        ``starts``: per start its values, ``start_rmse_spacing_m``, the fitted values,
        ``rmse_spacing_m``, ``cost``, ``nfev`` and scipy's ``status``.
    """
    return fit_models(model, [logs], settings)[0]


def _best_fit(model: str, logs: Sequence[DriverLog], settings: CarFollowingSettings,
              runs: list[dict], n_evaluations: int) -> dict:
    """:func:`fit_model`'s record from its starts' ``runs``: the lowest cost kept."""
    best = int(np.argmin([run["cost"] for run in runs]))
    params = settings.parameters(model, runs[best]["fitted"])
    simulated = simulate(model, params, logs, settings)
    dv = np.concatenate([v - log["v_hv"] for (_, v), log in zip(simulated, logs)])
    low, high = (np.array([settings.bounds[model][n][k] for n in FITTED[model]], dtype=float)
                 for k in (0, 1))
    at_bounds = [n for n in FITTED[model]
                 if np.isclose(runs[best]["fitted"][n], settings.bounds[model][n], rtol=1e-6,
                               atol=1e-6 * (high - low).max()).any()]
    return {"parameters": dataclasses.asdict(params), "at_bounds": at_bounds,
            "rmse_spacing_m": runs[best]["rmse_spacing_m"],
            "rmse_velocity_mps": float(np.sqrt(np.mean(dv**2))),
            "cost": runs[best]["cost"], "best_start": best,
            "n_evaluations": n_evaluations,
            "logs": [log.log_id for log in logs], "starts": runs}


def spacing_convention(logs: Mapping[str, DriverLog], settings: CarFollowingSettings) -> dict:
    """What the logged positions mean (module docstring), with the numbers read off ``logs``:
    the first-sample spacings and velocities, the smallest logged AV 2 - HV spacing and its
    log."""
    first = {i: {"av1_av2_m": float(log["p_av1"][0] - log["p_av2"][0]),
                 "av2_hv_m": float(log["p_av2"][0] - log["p_hv"][0]),
                 "max_abs_v_mps": float(max(abs(log[c][0]) for c in ("v_av1", "v_av2",
                                                                      "v_hv")))}
             for i, log in sorted(logs.items())}
    smallest = {i: float(np.min(log["p_av2"] - log["p_hv"])) for i, log in logs.items()}
    # AV 2's logged position against its logged velocity integrated (trapezoid), at the end
    drift = {i: float(log["p_av2"][-1] - log["p_av2"][0] - np.trapezoid(log["v_av2"], log["t_s"]))
             for i, log in sorted(logs.items())}
    worst = min(smallest, key=smallest.get)
    return {
        "positions": "one reference point per vehicle, the same on every vehicle: a position "
                     "difference is a spacing (front to front), not a net gap",
        "spacing": "p_av2 - p_hv (the contract's gap_hv)",
        "net_gap": "p_av2 - p_hv - vehicle_length_m (the IDM's and Gipps' s)",
        "vehicle_length_m": settings.vehicle_length_m,
        "vehicle_length_source": "not in the data: a configured value below the smallest "
                                 "logged spacing",
        "first_sample": first,
        "smallest_spacing_m": smallest[worst], "smallest_spacing_log": worst,
        "av2_position_minus_integrated_velocity_m": drift,
    }


# --- the models on the scored samples -----------------------------------------------------------

def sample_times(log: DriverLog, scored: ScoredLog, scoring: str) -> np.ndarray:
    """The scored samples' times from the log's first sample (s): ``scored.t_s`` is that
    already on the resampled grid (``pipeline``); ``published`` scores the log's own times."""
    return scored.t_s if scoring == "pipeline" else scored.t_s - log["t_s"][0]


def on_samples(model: str, params, log: DriverLog, scored: ScoredLog, scoring: str,
               settings: CarFollowingSettings) -> tuple[np.ndarray, np.ndarray]:
    """The model's simulated HV (position m, velocity m/s) at the samples ``scoring`` scores
    (``scored``, :func:`mixedplatoon.models.scoring.scored_log`), the run free from the log's
    start."""
    return simulate(model, params, [log], settings, [sample_times(log, scored, scoring)])[0]


def idm_residual_data(arx: ArxModel, params: IdmParameters, logs: Sequence[DriverLog],
                      stride: int, scoring: str, settings: CarFollowingSettings
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The IDM's residual data, built as the ARX's is (:func:`mixedplatoon.models.scoring
    .residual_data`): on the samples ``scoring`` scores (the ARX ``arx`` gives only their
    times), inputs ``a_{k-1}`` and targets ``v_H[k] - IDM[k]`` for k >= 1, the logs
    concatenated, every ``stride``-th kept."""
    inputs, targets = [], []
    for log in logs:
        scored = scored_log(arx, log, scoring)
        _, v_idm = on_samples("idm", params, log, scored, scoring, settings)
        keep = scored.k >= 1
        inputs.append(scored.inputs[keep])
        targets.append(scored.v_hv_mps[keep] - v_idm[keep])
    return np.concatenate(inputs)[::stride], np.concatenate(targets)[::stride]


# --- the record ---------------------------------------------------------------------------------

def record_problems(path: Path) -> list[str]:
    """What is wrong with a ``car_following.json`` (the artifact checks'): a missing file or key
    of the contract, a pooled fit that does not read or holds a non-finite value."""
    from mixedplatoon.core.contract import CAR_FOLLOWING_KEYS

    try:
        record = json.loads(Path(path).read_text())
        problems = [f"{path}: missing key {k!r}" for k in CAR_FOLLOWING_KEYS if k not in record]
        for model in MODELS:
            if not all(map(np.isfinite, vars(read_car_following(path, model)).values())):
                problems.append(f"{path}: pooled.{model}: a value is not finite")
    except (OSError, ValueError, AttributeError, TypeError) as err:
        return [f"{path}: not a readable car-following record ({err})"]
    return problems


def read_car_following(path: str | Path, model: str, which: str = "pooled"):
    """The fitted parameters of ``model`` (``idm`` or ``gipps``) from a
    ``car_following.json``: the pooled fit, or driver ``which``'s.

    Returns
    -------
    IdmParameters or GippsParameters

    Raises
    ------
    CarFollowingError
        naming the file and the key, for a missing file, model, driver or field.
    """
    path = Path(path)
    if model not in RECORDS:
        raise CarFollowingError(f"{path}: model {model!r}; expected one of {MODELS}")
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        raise CarFollowingError(f"{path}: not found (run the car-following fit first)") from None
    except json.JSONDecodeError as err:
        raise CarFollowingError(f"{path}: not valid JSON ({err})") from None
    section = record.get("pooled") if which == "pooled" else \
        record.get("per_driver", {}).get(which)
    if section is None or model not in section:
        known = ["pooled", *sorted(record.get("per_driver", {}))]
        raise CarFollowingError(f"{path}: no {model!r} fit for {which!r} (fits: {known})")
    fields = {f.name for f in dataclasses.fields(RECORDS[model])}
    values = section[model]
    if set(values) != fields:
        raise CarFollowingError(f"{path}: {which}.{model}: keys {sorted(values)}; expected "
                                f"{sorted(fields)}")
    return RECORDS[model](**{k: float(v) for k, v in values.items()})
