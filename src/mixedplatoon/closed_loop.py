"""Stage ``control``: the simulated mixed platoon under the nominal MPC and the GP-MPC.

Command line (Snakemake rules ``simulate_platoon`` and ``tabulate_closed_loop``)::

    python -m mixedplatoon.closed_loop simulate --arx results/<v>/identify/arx.json \\
        --gp-exact results/<v>/gp/exact.npz --gp-sparse results/<v>/gp/sparse.npz \\
        --params '<control json>' --scenario '<{"name": ..., <scenario entry>} json>' \\
        --out-dir results/<v>/closed_loop/<scenario> --fig-dir results/<v>/figures

    python -m mixedplatoon.closed_loop sensitivity --arx ... --gp-exact ... --gp-sparse ... \\
        --residuals results/<v>/gp/residuals.npz --params '<control json>' \\
        --sensitivity '<control.sensitivity json>' --scenario '<json>' \\
        --out results/<v>/tables/closed_loop_sensitivity.csv

    python -m mixedplatoon.closed_loop tabulate --params '<control json>' \\
        --scenarios '<scenarios json>' --run-dir results/<v>/closed_loop \\
        --out results/<v>/tables/closed_loop.csv --fig-dir results/<v>/figures \\
        --inputs results/<v>/identify/arx.json ... --extra-outputs <benchmark csv>

``simulate`` runs one scenario with both controllers in lockstep (their steps alternate), so
their step times are measured side by side under the same machine conditions; it writes
``<controller>.csv`` (the per-step trace), ``<controller>.json`` (run metadata) and the
three-panel figure per controller. ``sensitivity`` reruns one scenario with the plant or the
settings changed case by case (``control.sensitivity``). ``tabulate`` collects a variant's runs into
``closed_loop.csv``, draws the HV-gap overlay per scenario and writes the stage manifest.

The plant (REFERENCE.md section 2): AVs are double integrators, eq. (9); the HV is ARX + the
exact GP's mean, with the ARX part on its own ARX history::

    v_arx[k+1] = -sum_i c_i v_arx[k+1-i] + sum_i b_i v_last[k+1-i]
    v_hv[k+1]  = max(v_hv_min, v_arx[k+1] + mu(v_hv[k], v_last[k]))
    p_hv[k+1]  = p_hv[k] + T v_hv[k]

applied once per loop step whatever the ARX's own sample time (recorded beside the results),
with the coefficients rounded to ``arx_round_decimals`` when that is set (MPC and plant alike).
Before ``t = 0`` every vehicle is taken to have held its initial velocity. The controller
measures every position and AV velocity at step k, and the HV velocity ``hv_velocity_delay_steps``
steps late (the published loop hands its MPC the HV velocity of the previous step).

Step time (``step_s``) is the controller's work per step measured with ``time.perf_counter``:
the solve, then the plan's rollout, checks and (GP-MPC) the sparse GP at the plan's points,
whose mean and spread are the next step's GP parameters. The loop is run
``timing_repeats`` times (it is deterministic, so every run takes the same decisions) and each
step's time is its median over the runs (:func:`simulate_timed`); the slowest single step of
any run is reported beside it. The trace has one row per step (the
state at the step and the acceleration applied in it); the state after the last step (the
final positions at t = duration) is in the run's JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import itertools
import json
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.arx import ARX_ORDER, ArxModel
from mixedplatoon.mpc import (
    FALLBACK_STATUSES,
    Measurement,
    MpcController,
    MpcSettings,
)
from mixedplatoon.provenance import atomic_outputs, write_json_atomic, write_manifest

CONTROLLERS = ("nominal", "gpmpc")
LOOP_KEYS = ("hv_velocity_delay_steps", "reference_preview", "plant_v_hv_min_mps",
             "arx_round_decimals", "timing_repeats")


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A closed-loop scenario (config ``scenarios.<name>``); index 0 is the lead AV."""

    name: str
    n_av: int
    duration_s: float
    reference_times_s: tuple[float, ...]
    reference_mps: tuple[float, ...]
    p0_av_m: tuple[float, ...]
    p0_hv_m: float
    v0_av_mps: tuple[float, ...]
    v0_hv_mps: float

    def reference(self, t_s: np.ndarray) -> np.ndarray:
        """Piecewise-constant lead reference: each value holds from its time on."""
        idx = np.searchsorted(np.asarray(self.reference_times_s), np.asarray(t_s) + 1e-9) - 1
        return np.asarray(self.reference_mps)[np.clip(idx, 0, None)]

    @classmethod
    def from_config(cls, name: str, entry: Mapping[str, object]) -> Scenario:
        """Parse one ``scenarios`` entry; errors name the scenario and key.

        Keys: ``n_av``, ``duration_s``, ``reference_mps`` (list of ``[t_s, v]``, first at 0),
        either ``initial_positions_m`` (n_av + 1 values, AVs then HV) or ``initial_gaps_m``
        (one value or n_av values: AV-AV gaps then the HV gap; lead AV at 0), and
        ``initial_velocities_mps`` (one value or n_av + 1 values).
        """
        where = f"scenario {name!r}"
        try:
            n_av = int(entry["n_av"])
            duration_s = float(entry["duration_s"])
            steps = [(float(t), float(v)) for t, v in entry["reference_mps"]]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{where}: expected n_av, duration_s and reference_mps as a list of "
                             f"[t_s, v_mps] pairs ({err!r})") from None
        if n_av < 1:
            raise ValueError(f"{where}: n_av = {n_av}, expected at least 1")
        increasing = all(a[0] < b[0] for a, b in itertools.pairwise(steps))
        if not steps or steps[0][0] != 0.0 or not increasing:
            raise ValueError(f"{where}: reference_mps times must start at 0 and increase")
        if ("initial_positions_m" in entry) == ("initial_gaps_m" in entry):
            raise ValueError(f"{where}: give exactly one of initial_positions_m, initial_gaps_m")
        if "initial_positions_m" in entry:
            positions = [float(p) for p in entry["initial_positions_m"]]
            if len(positions) != n_av + 1:
                raise ValueError(f"{where}: initial_positions_m has {len(positions)} values, "
                                 f"expected n_av + 1 = {n_av + 1} (AVs, then the HV)")
        else:
            gaps = np.broadcast_to(np.asarray(entry["initial_gaps_m"], float), (n_av,)) \
                if np.ndim(entry["initial_gaps_m"]) == 0 else np.asarray(entry["initial_gaps_m"],
                                                                        float)
            if gaps.shape != (n_av,):
                raise ValueError(f"{where}: initial_gaps_m has {gaps.size} values, expected one "
                                 f"or n_av = {n_av}")
            positions = list(-np.concatenate([[0.0], np.cumsum(gaps)]))
        v0 = entry.get("initial_velocities_mps", 0.0)
        velocities = [float(v0)] * (n_av + 1) if np.ndim(v0) == 0 else [float(v) for v in v0]
        if len(velocities) != n_av + 1:
            raise ValueError(f"{where}: initial_velocities_mps has {len(velocities)} values, "
                             f"expected one or n_av + 1 = {n_av + 1}")
        return cls(name, n_av, duration_s, tuple(t for t, _ in steps), tuple(v for _, v in steps),
                   tuple(positions[:-1]), positions[-1], tuple(velocities[:-1]), velocities[-1])


@dataclasses.dataclass(frozen=True)
class LoopSettings:
    """How the loop wires plant and controller (config ``control``)."""

    hv_velocity_delay_steps: int
    reference_preview: bool
    plant_v_hv_min_mps: float | None
    arx_round_decimals: int | None = None
    timing_repeats: int = 1      # runs of the (deterministic) loop whose step times are pooled

    @classmethod
    def from_params(cls, params: Mapping[str, object]) -> LoopSettings:
        missing = [k for k in LOOP_KEYS if k not in params]
        if missing:
            raise ValueError(f"control parameters: missing keys {missing}")
        delay = int(params["hv_velocity_delay_steps"])
        if delay < 0:
            raise ValueError(f"control parameter 'hv_velocity_delay_steps' = {delay}: "
                             "expected >= 0")
        repeats = int(params["timing_repeats"])
        if repeats < 1:
            raise ValueError(f"control parameter 'timing_repeats' = {repeats}: expected >= 1")
        v_min, decimals = params["plant_v_hv_min_mps"], params["arx_round_decimals"]
        return cls(delay, bool(params["reference_preview"]),
                   None if v_min is None else float(v_min),
                   None if decimals is None else int(decimals), repeats)

    def loop_arx(self, arx: ArxModel) -> ArxModel:
        """The ARX the loop runs (MPC and plant alike): ``arx``, rounded to
        ``arx_round_decimals`` when set (the published code hard-codes 4-decimal values)."""
        if self.arx_round_decimals is None:
            return arx
        d = self.arx_round_decimals
        return ArxModel(arx.dt_s, tuple(round(x, d) for x in arx.c),
                        tuple(round(x, d) for x in arx.b))


@dataclasses.dataclass(frozen=True, eq=False)
class HumanPlant:
    """The simulated HV: ARX plus the exact GP's mean (``gp`` None: ARX alone).

    Only the GP mean is needed, ``k(a, points) @ alpha`` (the predictor's documented mean), so
    the plant does not pay for the exact GP's variance.
    """

    arx: ArxModel
    gp: object | None
    v_min_mps: float | None

    def gp_mean(self, v_hv_mps: float, v_last_mps: float) -> float:
        if self.gp is None:
            return 0.0
        k = self.gp.cross_kernel(np.array([[v_hv_mps, v_last_mps]]))
        return float(k[0] @ self.gp.alpha)

    def next_velocity(self, v_arx_hist: np.ndarray, v_last_hist: np.ndarray, v_hv_mps: float,
                      v_last_mps: float) -> tuple[float, float]:
        """(ARX velocity, corrected velocity) at k+1 from the histories at k, most recent first."""
        v_arx = float(-np.dot(self.arx.c, v_arx_hist) + np.dot(self.arx.b, v_last_hist))
        v_hv = v_arx + self.gp_mean(v_hv_mps, v_last_mps)
        if self.v_min_mps is not None:
            v_hv = max(self.v_min_mps, v_hv)
        return v_arx, v_hv


@dataclasses.dataclass(frozen=True)
class Trace:
    """Per-step arrays of one closed-loop run (K steps, K + 1 samples)."""

    t_s: np.ndarray          # (K+1,)
    v_ref_mps: np.ndarray    # (K+1,)
    p_av_m: np.ndarray       # (K+1, M)
    v_av_mps: np.ndarray     # (K+1, M)
    a_av_mps2: np.ndarray    # (K+1, M), NaN in the last sample (no step)
    p_hv_m: np.ndarray
    v_hv_mps: np.ndarray
    tightening_m: np.ndarray  # largest tightening of the step's problem (horizon end), m
    slack_m: np.ndarray       # the step's plan's largest gap shortfall, m
    step_s: np.ndarray
    status: tuple[str, ...]          # one per step (K)
    solver_status: tuple[str, ...]

    def to_frame(self) -> pd.DataFrame:
        """One row per step (the state at the step, the acceleration applied in it)."""
        M, K = self.p_av_m.shape[1], len(self.status)
        cols = {"t": self.t_s[:K], "v_ref": self.v_ref_mps[:K]}
        for i in range(M):
            cols.update({f"p_av{i + 1}": self.p_av_m[:K, i], f"v_av{i + 1}": self.v_av_mps[:K, i],
                         f"a_av{i + 1}": self.a_av_mps2[:K, i]})
        cols.update(p_hv=self.p_hv_m[:K], v_hv=self.v_hv_mps[:K],
                    gap_hv=self.p_av_m[:K, -1] - self.p_hv_m[:K], tightening=self.tightening_m[:K],
                    step_s=self.step_s[:K], status=list(self.status), slack_m=self.slack_m[:K],
                    solver_status=list(self.solver_status))
        return pd.DataFrame(cols)

    def final_state(self) -> dict:
        """The state after the last step (t = duration): positions and velocities."""
        return {"t": float(self.t_s[-1]), "p_av": self.p_av_m[-1].tolist(),
                "v_av": self.v_av_mps[-1].tolist(), "p_hv": float(self.p_hv_m[-1]),
                "v_hv": float(self.v_hv_mps[-1])}


def trace_columns(n_av: int) -> list[str]:
    """The trace columns of the artifact contract, then the extra ones (slack, solver status)."""
    vehicles = [f"{q}_av{i}" for i in range(1, n_av + 1) for q in ("p", "v", "a")]
    return ["t", "v_ref", *vehicles, "p_hv", "v_hv", "gap_hv", "tightening", "step_s", "status",
            "slack_m", "solver_status"]


def _history(values: np.ndarray, k: int, n: int, before_start: float) -> np.ndarray:
    """``values[k], values[k-1], ..., values[k-n+1]``, ``before_start`` for negative indices."""
    idx = np.arange(k, k - n, -1)
    out = np.where(idx >= 0, values[np.clip(idx, 0, None)], before_start)
    return out.astype(np.float64)


def measurement(k: int, scenario: Scenario, settings: MpcSettings, loop: LoopSettings,
                t_s: np.ndarray, p_av: np.ndarray, v_av: np.ndarray, p_hv: np.ndarray,
                v_hv: np.ndarray) -> Measurement:
    """What the controller knows at step k (the arrays hold samples 0..k)."""
    d, N, T = loop.hv_velocity_delay_steps, settings.horizon_steps, settings.dt_s
    hv = _history(v_hv, k - d, ARX_ORDER + 1, scenario.v0_hv_mps)
    last = _history(v_av[:, -1], k - 1, ARX_ORDER, scenario.v0_av_mps[-1])
    horizon_t = t_s[k] + T * np.arange(N + 1) if loop.reference_preview else np.full(N + 1,
                                                                                    t_s[k])
    return Measurement(p_av_m=p_av[k].copy(), v_av_mps=v_av[k].copy(), p_hv_m=float(p_hv[k]),
                       v_hv_mps=float(hv[0]), v_hv_hist_mps=hv[1:], v_last_hist_mps=last,
                       v_ref_mps=scenario.reference(horizon_t))


def closed_loop_steps(scenario: Scenario, controller: MpcController, plant: HumanPlant,
                      loop: LoopSettings) -> Iterator[int]:
    """One closed loop as a generator: each ``next()`` runs step k; its return value (the
    ``StopIteration.value``) is the :class:`Trace`. A failed step applies the fallback the
    controller returns. :func:`simulate` runs one loop, :func:`simulate_lockstep` several.
    """
    settings = controller.settings
    if controller.n_av != scenario.n_av:
        raise ValueError(f"scenario {scenario.name!r} has {scenario.n_av} AVs, the controller "
                         f"was built for {controller.n_av}")
    T, M = settings.dt_s, scenario.n_av
    K = round(scenario.duration_s / T)
    t_s = T * np.arange(K + 1)
    p_av, v_av = np.zeros((K + 1, M)), np.zeros((K + 1, M))
    a_av = np.full((K + 1, M), np.nan)
    p_hv, v_hv, v_arx = np.zeros(K + 1), np.zeros(K + 1), np.zeros(K + 1)
    p_av[0], v_av[0] = scenario.p0_av_m, scenario.v0_av_mps
    p_hv[0], v_hv[0], v_arx[0] = scenario.p0_hv_m, scenario.v0_hv_mps, scenario.v0_hv_mps
    tightening, slack = np.full(K + 1, np.nan), np.full(K + 1, np.nan)
    step_s = np.full(K + 1, np.nan)
    status, solver_status = [], []
    # Warm-up solve on the initial state (first-call allocations; part of building).
    controller.step(measurement(0, scenario, settings, loop, t_s, p_av, v_av, p_hv, v_hv), None)
    previous = None
    for k in range(K):
        meas = measurement(k, scenario, settings, loop, t_s, p_av, v_av, p_hv, v_hv)
        started = time.perf_counter()
        plan = controller.step(meas, previous)
        step_s[k] = time.perf_counter() - started
        previous = plan
        a = plan.first_acceleration
        a_av[k] = a
        tightening[k] = plan.tightening_m[-1]
        slack[k] = plan.slack_m
        status.append(plan.status)
        solver_status.append(plan.solver_status)
        v_av[k + 1] = v_av[k] + T * a
        p_av[k + 1] = p_av[k] + T * v_av[k]
        p_hv[k + 1] = p_hv[k] + T * v_hv[k]
        v_arx[k + 1], v_hv[k + 1] = plant.next_velocity(
            _history(v_arx, k, ARX_ORDER, scenario.v0_hv_mps),
            _history(v_av[:, -1], k, ARX_ORDER, scenario.v0_av_mps[-1]),
            v_hv[k], v_av[k, -1])
        yield k
    return Trace(t_s, scenario.reference(t_s), p_av, v_av, a_av, p_hv, v_hv, tightening, slack,
                 step_s, tuple(status), tuple(solver_status))


def simulate_lockstep(loops: Mapping[str, Iterator[int]]) -> dict[str, Trace]:
    """Advance several closed loops one step at a time, alternating which goes first.

    Their step times are then measured side by side under the same machine conditions, which
    is what a comparison of controllers' timings needs. Python's cyclic garbage collector is
    paused while the loops run.
    """
    names, traces = list(loops), {}
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        k = 0
        while len(traces) < len(names):
            order = names if k % 2 == 0 else names[::-1]
            for name in order:
                if name in traces:
                    continue
                try:
                    next(loops[name])
                except StopIteration as stop:
                    traces[name] = stop.value
            k += 1
    finally:
        if gc_was_enabled:
            gc.enable()
    return {name: traces[name] for name in names}


def simulate(scenario: Scenario, controller: MpcController, plant: HumanPlant,
             loop: LoopSettings) -> Trace:
    """Run one scenario in closed loop with one controller."""
    return simulate_lockstep({"run": closed_loop_steps(scenario, controller, plant, loop)})["run"]


def simulate_timed(scenario: Scenario, controllers: Mapping[str, MpcController],
                   plant: HumanPlant, loop: LoopSettings) -> tuple[dict[str, Trace], dict]:
    """The controllers in lockstep, run ``loop.timing_repeats`` times; per-step median times.

    The loop is deterministic (each run starts from freshly reset solvers), so every run takes
    the same decisions and only its timings differ; a run that does not is an error. Each
    step's time is the median over the runs, which keeps a step that the machine's scheduler
    happened to interrupt once from moving the table's means. Returns the traces (those of the
    first run, with the median step times) and, per controller, the raw timings:
    ``max_step_any_repeat_s`` (the slowest single step of any run) and the mean of each run.
    """
    runs = []
    for repeat in range(loop.timing_repeats):
        for controller in controllers.values():
            controller.reset_solver()
        runs.append(simulate_lockstep({name: closed_loop_steps(scenario, c, plant, loop)
                                       for name, c in controllers.items()}))
        for name, trace in runs[-1].items():
            first = runs[0][name]
            if not (np.array_equal(trace.a_av_mps2, first.a_av_mps2, equal_nan=True)
                    and np.array_equal(trace.p_hv_m, first.p_hv_m)):
                raise RuntimeError(
                    f"scenario {scenario.name!r}, controller {name!r}: timing run {repeat + 1} "
                    "took other decisions than run 1; the loop is not deterministic (set "
                    "control.timing_repeats to 1 to time a single run)")
    traces, timing = {}, {}
    for name in controllers:
        step_s = np.stack([run[name].step_s for run in runs])      # (repeats, K + 1)
        traces[name] = dataclasses.replace(runs[0][name], step_s=np.median(step_s, axis=0))
        timing[name] = {"timing_repeats": loop.timing_repeats,
                        "max_step_any_repeat_s": float(np.nanmax(step_s)),
                        "mean_step_per_repeat_s": np.nanmean(step_s, axis=1).tolist()}
    return traces, timing


def control_cost(frame: pd.DataFrame, n_av: int, settings: MpcSettings) -> float:
    """Eq. (18) summed over all AVs and the steps, as the published loop accumulates it.

    Per step k: ``Q1 (v1 - vref)^2 + Q2 sum_{m>=2} (v_m - v_{m-1})^2 + R sum_m a_m^2`` at the
    step's measured velocities and applied accelerations, summed over the K steps.
    """
    v = frame[[f"v_av{i + 1}" for i in range(n_av)]].to_numpy()
    a = frame[[f"a_av{i + 1}" for i in range(n_av)]].to_numpy()
    cost = settings.q_ref * np.sum((v[:, 0] - frame["v_ref"].to_numpy()) ** 2)
    cost += settings.q_follow * np.sum(np.diff(v, axis=1) ** 2)
    cost += settings.r_acc * np.sum(a**2)
    return float(cost)


def summarise(frame: pd.DataFrame, final: Mapping[str, object], scenario: str,
              controller: str, n_av: int, settings: MpcSettings,
              timing: Mapping[str, object] | None = None) -> dict:
    """One row of the closed-loop table from a trace and the final state (DESIGN.md sec. 3).

    Final positions are those after the last step (t = duration); the smallest gaps run over
    every sample, the final one included; step-time statistics over the K steps of the trace
    (per-step medians over the timing runs), with ``timing`` (:func:`simulate_timed`) adding
    the number of runs and the slowest single step of any run (without it: one run).
    """
    p_final = np.asarray(final["p_av"], dtype=np.float64)
    p_av = np.vstack([frame[[f"p_av{i + 1}" for i in range(n_av)]].to_numpy(), p_final])
    gap_hv = np.append(frame["gap_hv"].to_numpy(), p_final[-1] - float(final["p_hv"]))
    t = frame["step_s"].to_numpy()
    row = {"scenario": scenario, "controller": controller, "n_av": n_av}
    row.update({f"final_p_av{i + 1}": float(p_final[i]) for i in range(n_av)})
    row.update(
        final_p_hv=float(final["p_hv"]),
        min_gap_av=float(np.min(-np.diff(p_av, axis=1))) if n_av > 1 else np.nan,
        min_gap_hv=float(np.min(gap_hv)),
        mean_step_s=float(np.mean(t)), median_step_s=float(np.median(t)),
        max_step_s=float(np.max(t)), std_step_s=float(np.std(t)),
        control_cost=control_cost(frame, n_av, settings),
        failed_steps=int(frame["status"].isin(FALLBACK_STATUSES).sum()),
        slack_steps=int((frame["slack_m"] > settings.feasibility_tol).sum()),
        max_slack_m=float(frame["slack_m"].max()),
        max_tightening_m=float(frame["tightening"].max()),
        steps=len(frame),
        timing_repeats=int(timing["timing_repeats"]) if timing else 1,
        max_step_any_repeat_s=float(timing["max_step_any_repeat_s"]) if timing else
        float(np.max(t)),
    )
    return row


TABLE_HEAD = ("scenario", "controller", "n_av")
TABLE_TAIL = ("final_p_hv", "min_gap_av", "min_gap_hv", "mean_step_s", "median_step_s",
              "max_step_s", "std_step_s", "control_cost", "failed_steps", "slack_steps",
              "max_slack_m", "max_tightening_m", "steps", "timing_repeats",
              "max_step_any_repeat_s")


def closed_loop_table(rows: list[dict]) -> pd.DataFrame:
    """Rows of :func:`summarise` in the contract's column order; final_p_av up to max n_av."""
    max_av = max(int(r["n_av"]) for r in rows)
    columns = [*TABLE_HEAD, *(f"final_p_av{i + 1}" for i in range(max_av)), *TABLE_TAIL]
    return pd.DataFrame(rows).reindex(columns=columns)


def plot_run(frame: pd.DataFrame, n_av: int, gap_m: float, title: str, stem):
    """Velocities, positions and gaps: the paper's three panels."""
    from mixedplatoon.plotting import save_figure, subplots

    fig, axes = subplots(3, sharex=True)
    ax_v, ax_p, ax_g = axes[:, 0]
    t = frame["t"]
    ax_v.plot(t, frame["v_ref"], "k--", lw=1, label="reference")
    for i in range(n_av):
        ax_v.plot(t, frame[f"v_av{i + 1}"], lw=1, label=f"AV {i + 1}")
        ax_p.plot(t, frame[f"p_av{i + 1}"], lw=1, label=f"AV {i + 1}")
    ax_v.plot(t, frame["v_hv"], "k", lw=1.2, label="HV (ARX + GP)")
    ax_p.plot(t, frame["p_hv"], "k", lw=1.2, label="HV")
    for i in range(1, n_av):
        ax_g.plot(t, frame[f"p_av{i}"] - frame[f"p_av{i + 1}"], lw=1,
                  label=f"AV {i} - AV {i + 1}")
    ax_g.plot(t, frame["gap_hv"], "k", lw=1.2, label=f"AV {n_av} - HV")
    ax_g.axhline(gap_m, color="r", ls=":", lw=1, label="Delta")
    if np.nanmax(frame["tightening"]) > 0:
        ax_g.plot(t, gap_m + frame["tightening"], "r--", lw=0.8,
                  label="Delta + tightening (horizon end)")
    ax_v.set_ylabel("velocity (m/s)")
    ax_p.set_ylabel("position (m)")
    ax_g.set_ylabel("gap (m)")
    ax_g.set_xlabel("t (s)")
    ax_v.set_title(title, fontsize=9)
    for ax in axes[:, 0]:
        ax.legend(fontsize=6, ncol=3)
        ax.grid(alpha=0.3)
    return save_figure(fig, stem)


def plot_gap_overlay(frames: dict[str, pd.DataFrame], gap_m: float, title: str, stem):
    """HV gap of both controllers with Delta and the GP-MPC's tightened bound; the lower panel
    zooms in on the band just above Delta."""
    from mixedplatoon.plotting import save_figure, subplots

    fig, axes = subplots(2, sharex=True)
    for ax in axes[:, 0]:
        for controller, frame in frames.items():
            ax.plot(frame["t"], frame["gap_hv"], lw=1.2,
                    label=f"{controller}: min {frame['gap_hv'].min():.2f} m")
        ax.axhline(gap_m, color="r", ls=":", lw=1, label="Delta")
        if "gpmpc" in frames:
            f = frames["gpmpc"]
            ax.plot(f["t"], gap_m + f["tightening"], "r--", lw=0.8,
                    label="GP-MPC: Delta + Phi^-1(p) sqrt(Sigma) (horizon end)")
        ax.set_ylabel("last AV - HV gap (m)")
        ax.grid(alpha=0.3)
    low = min(min(float(f["gap_hv"].min()) for f in frames.values()), gap_m) - 2.0
    axes[1, 0].set_ylim(low, gap_m + 15.0)
    axes[0, 0].set_title(title, fontsize=9)
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].set_xlabel("t (s)")
    return save_figure(fig, stem)


def build_controller(params: Mapping[str, object], controller: str, n_av: int, arx: ArxModel,
                     sparse_gp=None) -> MpcController:
    if controller not in CONTROLLERS:
        raise ValueError(f"controller {controller!r}: expected one of {CONTROLLERS}")
    settings = MpcSettings.from_params(params)
    use_gp = controller == "gpmpc"
    if use_gp and sparse_gp is None:
        raise ValueError("controller 'gpmpc' needs the sparse GP (--gp-sparse)")
    return MpcController.build(settings, arx, n_av, use_gp, sparse_gp if use_gp else None)


def run_simulation(arx: ArxModel, exact_gp, sparse_gp, params: Mapping[str, object],
                   scenario: Scenario, controllers: tuple[str, ...] = CONTROLLERS
                   ) -> dict[str, tuple[pd.DataFrame, dict]]:
    """Build the controllers and run the scenario with all of them in lockstep.

    Returns controller name -> (trace frame, run metadata).
    """
    loop = LoopSettings.from_params(params)
    arx = loop.loop_arx(arx)
    plant = HumanPlant(arx, exact_gp, loop.plant_v_hv_min_mps)
    built = {name: build_controller(params, name, scenario.n_av, arx, sparse_gp)
             for name in controllers}
    traces, timing = simulate_timed(scenario, built, plant, loop)
    out = {}
    for name, controller in built.items():
        frame, final = traces[name].to_frame(), traces[name].final_state()
        summary = summarise(frame, final, scenario.name, name, scenario.n_av,
                            controller.settings, timing[name])
        out[name] = frame, {
            "scenario": scenario.name, "controller": name, "n_av": scenario.n_av,
            "solver": controller.settings.solver, "build_s": controller.build_s,
            "plan_function": controller.plan_function_kind,
            "loop_dt_s": controller.settings.dt_s, "arx_dt_s": arx.dt_s,
            "arx_steps_per_loop_step": 1, "arx": arx.to_json(),
            "hv_velocity_delay_steps": loop.hv_velocity_delay_steps,
            "timed_in_lockstep_with": [n for n in built if n != name],
            "status_counts": {s: int(n) for s, n in frame["status"].value_counts().items()},
            "final_state": final,
            "timing": timing[name],
            "summary": summary,
        }
    return out


def _read_gp(path: Path | None):
    if path is None:
        return None
    from mixedplatoon.gp_predict import GPPredictor

    return GPPredictor.from_npz(path)


def cmd_simulate(args) -> int:
    params = json.loads(args.params)
    entry = json.loads(args.scenario)
    scenario = Scenario.from_config(entry.pop("name"), entry)
    arx = ArxModel.read(args.arx)
    runs = run_simulation(arx, _read_gp(args.gp_exact), _read_gp(args.gp_sparse), params,
                          scenario)
    out_dir, fig_dir = Path(args.out_dir), Path(args.fig_dir)
    for name, (frame, meta) in runs.items():
        with atomic_outputs(out_dir / f"{name}.csv") as (tmp,):
            frame.to_csv(tmp, index=False, float_format="%.15g")
        write_json_atomic(out_dir / f"{name}.json", meta)
        s = meta["summary"]
        title = (f"{scenario.name}, {name} (solver {meta['solver']}): min HV gap "
                 f"{s['min_gap_hv']:.2f} m, failed steps {s['failed_steps']}")
        plot_run(frame, scenario.n_av, float(params["gap_m"]), title,
                 fig_dir / f"closed_loop_{scenario.name}_{name}")
        print(f"closed_loop: {scenario.name} {name}: ARX dt {arx.dt_s} s applied per loop step "
              f"of {meta['loop_dt_s']} s; statuses {meta['status_counts']}")
    summary = pd.DataFrame([meta["summary"] for _, meta in runs.values()])
    print(summary.T.to_string(header=False))
    return 0


SENSITIVITY_PLANTS = ("exact", "sparse", "none")


def refit_gp_mean(predictor, inputs: np.ndarray, targets: np.ndarray,
                  lengthscale_factor: float):
    """The exact GP's posterior mean with its length scales multiplied by a factor.

    ``alpha = (K + sigma^2 I)^-1 g`` on the GP's training data (eq. 7a), the other
    hyperparameters kept; a mean-only predictor (no variance arrays), which is all the plant
    uses.
    """
    from scipy.linalg import cho_factor, cho_solve

    from mixedplatoon.gp_predict import GPPredictor

    lengthscales = np.asarray(predictor.lengthscales, dtype=np.float64) * lengthscale_factor
    x = np.asarray(inputs, dtype=np.float64)
    d = (x[:, None, :] - x[None, :, :]) / lengthscales
    k = predictor.outputscale * np.exp(-0.5 * np.sum(d * d, axis=-1))
    k[np.diag_indices_from(k)] += predictor.noise_variance
    alpha = cho_solve(cho_factor(k, lower=True), np.asarray(targets, dtype=np.float64))
    empty = np.zeros((0, len(x)))
    return GPPredictor("exact", x, lengthscales, float(predictor.outputscale),
                       float(predictor.noise_variance), alpha, empty, empty)


def sensitivity_table(arx: ArxModel, exact_gp, sparse_gp, residuals: tuple | None,
                      params: Mapping[str, object], scenario: Scenario,
                      cases: list[Mapping[str, object]]) -> pd.DataFrame:
    """The scenario under both controllers for each case of ``control.sensitivity.cases``.

    A case may replace the plant's GP (``plant``: ``exact``, ``sparse`` or ``none``), scale the
    exact GP's length scales (``plant_lengthscale_factor``, refit on ``residuals`` =
    (inputs, targets) of the GP stage) and override control keys (``control``). Rows: case,
    controller and the closed-loop table's columns.
    """
    rows = []
    for case in cases:
        label = str(case["label"])
        plant_name = case.get("plant", "exact")
        if plant_name not in SENSITIVITY_PLANTS:
            raise ValueError(f"sensitivity case {label!r}: plant {plant_name!r}, expected one "
                             f"of {SENSITIVITY_PLANTS}")
        plant = {"exact": exact_gp, "sparse": sparse_gp, "none": None}[plant_name]
        factor = float(case.get("plant_lengthscale_factor", 1.0))
        if factor != 1.0:
            if plant_name != "exact" or residuals is None:
                raise ValueError(f"sensitivity case {label!r}: plant_lengthscale_factor needs "
                                 "the exact plant GP and the GP's residual data")
            plant = refit_gp_mean(exact_gp, residuals[0], residuals[1], factor)
        case_params = {**params, **(case.get("control") or {})}
        runs = run_simulation(arx, plant, sparse_gp, case_params, scenario)
        for _, meta in runs.values():
            rows.append({"case": label, **meta["summary"]})
    columns = list(closed_loop_table(rows).columns)
    return pd.DataFrame(rows).reindex(columns=["case", *columns])


def cmd_sensitivity(args) -> int:
    params = json.loads(args.params)
    spec = json.loads(args.sensitivity)
    entry = json.loads(args.scenario)
    scenario = Scenario.from_config(entry.pop("name"), entry)
    residuals = None
    if args.residuals is not None:
        with np.load(args.residuals, allow_pickle=False) as data:
            if "inputs" not in data.files or "targets" not in data.files:
                raise ValueError(f"{args.residuals}: expected arrays 'inputs' and 'targets'")
            residuals = (data["inputs"], data["targets"])
    table = sensitivity_table(ArxModel.read(args.arx), _read_gp(args.gp_exact),
                              _read_gp(args.gp_sparse), residuals, params, scenario,
                              spec["cases"])
    with atomic_outputs(args.out) as (tmp,):
        table.to_csv(tmp, index=False, float_format="%.6g")
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(table.drop(columns=["mean_step_s", "median_step_s", "max_step_s", "std_step_s"])
              .to_string(index=False))
    return 0


def cmd_tabulate(args) -> int:
    params = json.loads(args.params)
    scenarios = json.loads(args.scenarios)
    settings = MpcSettings.from_params(params)
    run_dir, fig_dir = Path(args.run_dir), Path(args.fig_dir)
    rows, outputs, inputs = [], [], [Path(p) for p in args.inputs]
    for name in scenarios:
        scenario = Scenario.from_config(name, scenarios[name])
        frames = {}
        for controller in CONTROLLERS:
            csv = run_dir / name / f"{controller}.csv"
            if not csv.is_file():
                raise ValueError(f"tabulate: trace {csv} is missing (run simulate first)")
            frame = pd.read_csv(csv, keep_default_na=False, na_values=[""])
            if missing := sorted(set(trace_columns(scenario.n_av)) - set(frame.columns)):
                raise ValueError(f"tabulate: {csv} lacks columns {missing}")
            run = json.loads((run_dir / name / f"{controller}.json").read_text())
            frames[controller] = frame
            if "timing" not in run:
                raise ValueError(f"tabulate: {run_dir / name / f'{controller}.json'} has no "
                                 "'timing' entry (written by an older simulate: rerun it)")
            rows.append(summarise(frame, run["final_state"], name, controller, scenario.n_av,
                                  settings, run["timing"]))
            outputs += [csv, run_dir / name / f"{controller}.json"]
            outputs += [fig_dir / f"closed_loop_{name}_{controller}.{e}" for e in ("png", "pdf")]
        outputs += plot_gap_overlay(frames, settings.gap_m, f"{name}: HV gap, both controllers",
                                    fig_dir / f"closed_loop_{name}_gap_overlay")
    table = closed_loop_table(rows)
    with atomic_outputs(args.out) as (tmp,):
        table.to_csv(tmp, index=False, float_format="%.6g")
    outputs.append(Path(args.out))
    outputs += [Path(p) for p in args.extra_outputs]
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(table.to_string(index=False))
    write_manifest(run_dir, "control", inputs, outputs, {"control": params,
                                                         "scenarios": scenarios})
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mixedplatoon.closed_loop",
                                     description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="one scenario, both controllers in lockstep")
    sim.add_argument("--arx", type=Path, required=True)
    sim.add_argument("--gp-exact", type=Path, required=True, help="exact GP of the simulated HV")
    sim.add_argument("--gp-sparse", type=Path, required=True, help="sparse GP of the GP-MPC")
    sim.add_argument("--params", required=True, help="control parameters as JSON")
    sim.add_argument("--scenario", required=True, help='{"name": ..., <scenario entry>} as JSON')
    sim.add_argument("--out-dir", type=Path, required=True,
                     help="writes <controller>.csv (trace) and <controller>.json per controller")
    sim.add_argument("--fig-dir", type=Path, required=True)
    tab = sub.add_parser("tabulate", help="table, overlay figures and manifest of a variant")
    tab.add_argument("--params", required=True, help="control parameters as JSON")
    tab.add_argument("--scenarios", required=True, help="the config's scenarios as JSON")
    tab.add_argument("--run-dir", type=Path, required=True)
    tab.add_argument("--out", type=Path, required=True)
    tab.add_argument("--fig-dir", type=Path, required=True)
    tab.add_argument("--inputs", nargs="*", default=[], help="stage inputs for the manifest")
    tab.add_argument("--extra-outputs", nargs="*", default=[],
                     help="other outputs of the stage to list in its manifest")
    sen = sub.add_parser("sensitivity", help="one scenario under several plants/settings")
    sen.add_argument("--arx", type=Path, required=True)
    sen.add_argument("--gp-exact", type=Path, required=True)
    sen.add_argument("--gp-sparse", type=Path, required=True)
    sen.add_argument("--residuals", type=Path, help="the GP stage's residual data (npz)")
    sen.add_argument("--params", required=True, help="control parameters as JSON")
    sen.add_argument("--sensitivity", required=True, help="control.sensitivity as JSON")
    sen.add_argument("--scenario", required=True, help='{"name": ..., <entry>} as JSON')
    sen.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        return {"simulate": cmd_simulate, "tabulate": cmd_tabulate,
                "sensitivity": cmd_sensitivity}[args.command](args)
    except ValueError as err:
        print(f"closed_loop {args.command}: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
