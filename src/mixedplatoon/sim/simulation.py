"""The closed loop: a platoon of AVs under one controller, the simulated human behind it.

:func:`closed_loop_steps` runs one scenario step by step (a generator, so several loops can run
side by side, :func:`simulate_lockstep`); :func:`simulate` runs one. Per step k the controller
measures every position and AV velocity at k, and the HV velocity ``hv_velocity_delay_steps``
steps late (the published loop hands its MPC the HV velocity of the previous step); the first
planned acceleration is applied to the AVs (double integrators, eq. 9), and the human plant
(:mod:`mixedplatoon.sim.human`) advances on the last AV's velocity and the HV gap. Before ``t = 0``
every vehicle is taken to have held its initial velocity. Step time (``step_s``) is the
controller's work per step measured with ``time.perf_counter``: the solve, then the plan's
rollout, checks and (GP-MPC) the sparse GP at the plan's points, whose mean and spread are the
next step's GP parameters.

The loop's states, the measurement (:func:`measurement` defines it; the loop reads it as
views) and the step's dynamics are :class:`PlatoonLanes`, for one run or for many stepped
together. The step itself is written once, :meth:`ClosedLoop.step` (the measurement, the
controller's plan for each lane, :class:`~mixedplatoon.control.mpc_lanes.MpcLanes`, the plant's
advance); what a loop keeps of it is the recorders it passes in (:class:`StepRecorder`): the
trace (:class:`TraceRecorder`, here, one lane, each step one timed
:meth:`MpcController.solve`), the Monte Carlo's lean counts
(:class:`mixedplatoon.sim.mc_loop.LeanCounts`, many lanes), the solver benchmark's problems
(:class:`mixedplatoon.studies.bench_mpc.ProblemRecorder`).

The trace has one row per step (the state at the step and the acceleration applied in it); the
state after the last step (the final positions at t = duration) is :meth:`Trace.final_state`.
"""

from __future__ import annotations

import dataclasses
import gc
from collections.abc import Iterator, Mapping, Sequence
from typing import Protocol

import numpy as np
import pandas as pd

from mixedplatoon.control.hv_predictor import FreeArx
from mixedplatoon.control.mpc import Measurement, MpcController, MpcSettings
from mixedplatoon.control.mpc_lanes import MpcLanes
from mixedplatoon.models.arx import ARX_ORDER, ArxModel, rounded
from mixedplatoon.sim.human import HumanModel, PlantLanes, start_lanes
from mixedplatoon.sim.platoon import Scenario

LOOP_KEYS = ("hv_velocity_delay_steps", "reference_preview", "plant_v_hv_min_mps",
             "arx_round_decimals", "timing_repeats")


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
        return rounded(arx, self.arx_round_decimals)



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



def _history(values: np.ndarray, k: int, n: int, before_start: float) -> np.ndarray:
    """``values[k], values[k-1], ..., values[k-n+1]``, ``before_start`` for negative indices."""
    idx = np.arange(k, k - n, -1)
    out = np.where(idx >= 0, values[np.clip(idx, 0, None)], before_start)
    return out.astype(np.float64)


def measurement(k: int, scenario: Scenario, settings: MpcSettings, loop: LoopSettings,
                t_s: np.ndarray, p_av: np.ndarray, v_av: np.ndarray, p_hv: np.ndarray,
                v_hv: np.ndarray) -> Measurement:
    """What the controller knows at step k (the arrays hold samples 0..k): the definition, which
    :meth:`PlatoonLanes.measurement` follows with views."""
    d, N, T = loop.hv_velocity_delay_steps, settings.horizon_steps, settings.dt_s
    hv = _history(v_hv, k - d, ARX_ORDER + 1, scenario.v0_hv_mps)
    last = _history(v_av[:, -1], k - 1, ARX_ORDER, scenario.v0_av_mps[-1])
    horizon_t = t_s[k] + T * np.arange(N + 1) if loop.reference_preview else np.full(N + 1,
                                                                                    t_s[k])
    return Measurement(p_av_m=p_av[k].copy(), v_av_mps=v_av[k].copy(), p_hv_m=float(p_hv[k]),
                       v_hv_mps=float(hv[0]), v_hv_hist_mps=hv[1:], v_last_hist_mps=last,
                       v_ref_mps=scenario.reference(horizon_t))


class PlatoonLanes:
    """The states of ``n`` closed-loop runs of one scenario stepped together (lanes), on arrays
    (sample, lane, ...) allocated once: the AVs' positions and velocities (samples 0..K), their
    accelerations (steps), the HV's position, and the HV's and the last AV's velocities after
    :attr:`pad` samples of the values before t = 0, so that every history the controller
    measures is a view (:meth:`measurement`, :meth:`measured`). :meth:`advance` applies a
    step: the AVs are double integrators (eq. 9), the human plant advances on the last AV's
    velocity and the HV gap at step k. A single run is one lane (:func:`closed_loop_steps`).

    With the ``free_arx`` HV predictor (``settings.hv_predictor``) the lanes also carry the
    controller's free-run ARX (:class:`~mixedplatoon.control.hv_predictor.FreeArx`, on the
    controller's ARX ``arx``, advanced on the last AVs' velocities; its velocities kept after
    :attr:`pad` samples like the HV's), whose velocity and history the measurements hand the
    controller as the ARX recursion's start.
    """

    def __init__(self, scenario: Scenario, settings: MpcSettings, loop: LoopSettings, n: int,
                 arx: ArxModel | None = None):
        if settings.free_run and arx is None:
            raise ValueError(f"control parameter 'hv_predictor' = {settings.hv_predictor!r}: "
                             "the loop carries the controller's free-run ARX; pass the "
                             "controller's ARX (PlatoonLanes(..., arx=controller.arx))")
        self.free = FreeArx(arx, n) if settings.free_run else None
        T, N, M = settings.dt_s, settings.horizon_steps, scenario.n_av
        self.scenario, self.T, self.M, self.n = scenario, T, M, n
        self.K = K = round(scenario.duration_s / T)
        self.delay = loop.hv_velocity_delay_steps
        self.pad = pad = ARX_ORDER + 2 + self.delay       # history views never reach index -1
        self.t_s = T * np.arange(K + 1)
        # Each step's reference row, made as measurement() makes it.
        self.v_ref_rows = np.stack([
            scenario.reference(self.t_s[k] + T * np.arange(N + 1) if loop.reference_preview
                               else np.full(N + 1, self.t_s[k])) for k in range(K)])
        self.p_av, self.v_av = np.empty((K + 1, n, M)), np.empty((K + 1, n, M))
        self.a_av, self.p_hv = np.empty((K, n, M)), np.empty((K + 1, n))
        self.v_hv_pad, self.v_last_pad = np.empty((K + 1 + pad, n)), np.empty((K + 1 + pad, n))
        self.v_free_pad = np.empty((K + 1 + pad, n)) if self.free is not None else None
        self._scratch, self._gap = np.empty((n, M)), np.empty(n)

    def start(self) -> None:
        """Every lane at the scenario's initial state, having held it before t = 0."""
        sc, pad = self.scenario, self.pad
        self.p_av[0], self.v_av[0], self.p_hv[0] = sc.p0_av_m, sc.v0_av_mps, sc.p0_hv_m
        self.v_hv_pad[:pad + 1] = sc.v0_hv_mps
        self.v_last_pad[:pad] = sc.v0_av_mps[-1]
        if self.free is not None:
            self.free.start(sc.v0_hv_mps, sc.v0_av_mps[-1])
            self.v_free_pad[:pad + 1] = sc.v0_hv_mps

    def measurement(self, k: int, lane: int) -> Measurement:
        """Lane ``lane``'s :class:`~mixedplatoon.control.mpc.Measurement` at step k (views)."""
        i, pad = k - self.delay + self.pad, self.pad
        hv, last = self.v_hv_pad[:, lane], self.v_last_pad[:, lane]
        if self.free is not None:
            free, f = self.v_free_pad[:, lane], k + pad
            return Measurement(self.p_av[k, lane], self.v_av[k, lane], float(self.p_hv[k, lane]),
                               float(hv[i]), free[f - 1:f - ARX_ORDER - 1:-1],
                               last[k - 1 + pad:k - 1 - ARX_ORDER + pad:-1], self.v_ref_rows[k],
                               float(free[f]))
        return Measurement(self.p_av[k, lane], self.v_av[k, lane], float(self.p_hv[k, lane]),
                           float(hv[i]), hv[i - 1:i - ARX_ORDER - 1:-1],
                           last[k - 1 + pad:k - 1 - ARX_ORDER + pad:-1], self.v_ref_rows[k])

    def measured(self, k: int) -> tuple[np.ndarray, ...]:
        """Every lane's measurement at step k as arrays, lane first (the reference row is the
        same for every lane), in the order of the fields of a Measurement."""
        i, pad = k - self.delay + self.pad, self.pad
        hv, last = self.v_hv_pad, self.v_last_pad
        last_hist = last[k - 1 + pad:k - 1 - ARX_ORDER + pad:-1].T
        if self.free is not None:
            free, f = self.v_free_pad, k + pad
            return (self.p_av[k], self.v_av[k], self.p_hv[k, :, None], hv[i, :, None],
                    free[f - 1:f - ARX_ORDER - 1:-1].T, last_hist, self.v_ref_rows[k],
                    free[f, :, None])
        return (self.p_av[k], self.v_av[k], self.p_hv[k, :, None], hv[i, :, None],
                hv[i - 1:i - ARX_ORDER - 1:-1].T, last_hist, self.v_ref_rows[k])

    def advance(self, k: int, a_mps2: np.ndarray, plants: PlantLanes) -> None:
        """Step k of every lane: the accelerations ``a_mps2`` (lane, AV) applied, the HVs
        advanced by ``plants`` (one lane each) on the last AVs' velocities."""
        T, pad, tmp = self.T, self.pad, self._scratch
        p_av, v_av, hv = self.p_av, self.v_av, self.v_hv_pad
        self.a_av[k] = a_mps2
        np.add(v_av[k], np.multiply(T, self.a_av[k], out=tmp), out=v_av[k + 1])
        np.add(p_av[k], np.multiply(T, v_av[k], out=tmp), out=p_av[k + 1])
        np.add(self.p_hv[k], np.multiply(T, hv[k + pad], out=tmp[:, 0]), out=self.p_hv[k + 1])
        self.v_last_pad[k + pad] = v_av[k, :, -1]
        if self.free is not None:
            self.free.advance(self.v_last_pad[k + pad])
            self.v_free_pad[k + 1 + pad] = self.free.v_arx_mps
        np.subtract(p_av[k, :, -1], self.p_hv[k], out=self._gap)
        plants.advance(self.v_last_pad[k + pad], self._gap, hv[k + 1 + pad])

    def lane(self, name: str, lane: int) -> np.ndarray:
        """Lane ``lane``'s samples of array ``name`` (``p_av``, ``v_av``, ``a_av``, ``p_hv``,
        ``v_hv`` without the samples before t = 0, ``v_hv_pad``), a contiguous copy."""
        if name == "v_hv":
            return np.ascontiguousarray(self.v_hv_pad[self.pad:, lane])
        return np.ascontiguousarray(getattr(self, name)[:, lane])


class StepRecorder(Protocol):
    """What a loop keeps of its steps: :meth:`ClosedLoop.step` calls :meth:`record` once per
    step, after the controller's plans and before the plant's advance."""

    def record(self, k: int, run: ClosedLoop) -> None:
        """Step k of ``run``: its states up to sample k in ``run.state``, the step's plans in
        ``run.lanes`` (:attr:`~mixedplatoon.control.mpc_lanes.MpcLanes.first_acceleration`, ...,
        :meth:`~mixedplatoon.control.mpc_lanes.MpcLanes.plan`, the solves' times ``solve_s``)."""


class ClosedLoop:
    """``n`` closed-loop runs of one scenario under one controller, stepped together (lanes):
    the loop's one step (:meth:`step`: the measurement, the controller's plan for each lane,
    the plant's advance), whatever is kept of it (the recorders passed in). One run with its
    trace (:func:`closed_loop_steps`, :class:`TraceRecorder`), many seeds with their metrics
    (:class:`mixedplatoon.sim.mc_loop.LeanLoop`), the solver benchmark's problems
    (:func:`mixedplatoon.studies.bench_mpc.record_problems`) are this loop.

    The states are :attr:`state` (:class:`PlatoonLanes`, allocated once), the controller's
    lanes :attr:`lanes` (:class:`~mixedplatoon.control.mpc_lanes.MpcLanes`; ``alone``: every lane's
    step is one timed :meth:`MpcController.solve`, as the closed-loop stage times it), the
    human plants those of the last :meth:`start`.
    """

    def __init__(self, scenario: Scenario, controller: MpcController, loop: LoopSettings,
                 n: int, alone: bool = False):
        settings = controller.settings
        if controller.n_av != scenario.n_av:
            raise ValueError(f"scenario {scenario.name!r} has {scenario.n_av} AVs, the "
                             f"controller was built for {controller.n_av}")
        self.scenario = scenario
        self.state = PlatoonLanes(scenario, settings, loop, n,
                                  controller.arx if settings.free_run else None)
        self.lanes = MpcLanes(controller, n, alone)
        self.K = self.state.K
        self._plants: PlantLanes | None = None

    def start(self, human: HumanModel, rngs: Sequence[np.random.Generator]) -> None:
        """New runs, lane i's human drawing from ``rngs[i]``, from the scenario's initial
        state, without previous plans."""
        sc = self.scenario
        self._plants = start_lanes(human, sc.v0_hv_mps, sc.v0_av_mps[-1], rngs)
        self.state.start()
        self.lanes.start()

    def warm_up(self) -> None:
        """The controller's step on the initial state, kept by no one (its first-call
        allocations, part of building); the runs then start without previous plans."""
        self.lanes.step(0, self.state)
        self.lanes.start()

    def step(self, k: int, recorders: Sequence[StepRecorder]) -> None:
        """Step k of every lane: the measurement at k, the controller's plans, each of
        ``recorders`` told, the first planned accelerations applied and the plants advanced."""
        state, lanes = self.state, self.lanes
        lanes.step(k, state)
        for recorder in recorders:
            recorder.record(k, self)
        state.advance(k, lanes.first_acceleration, self._plants)


class TraceRecorder:
    """The trace of lane ``lane``: per step its plan's largest tightening (horizon end, m), gap
    shortfall (m), statuses and the solve's time (s; NaN for a lane solved with others);
    :meth:`trace` makes the :class:`Trace` after the last step."""

    def __init__(self, steps: int, lane: int = 0):
        self.lane = lane
        self.tightening_m, self.slack_m = np.full(steps + 1, np.nan), np.full(steps + 1, np.nan)
        self.step_s = np.full(steps + 1, np.nan)
        self.status: list[str] = []
        self.solver_status: list[str] = []

    def record(self, k: int, run: ClosedLoop) -> None:
        plan = run.lanes.plan(self.lane)
        self.step_s[k] = run.lanes.solve_s[self.lane]
        self.tightening_m[k] = plan.tightening_m[-1]
        self.slack_m[k] = plan.slack_m
        self.status.append(plan.status)
        self.solver_status.append(plan.solver_status)

    def trace(self, state: PlatoonLanes) -> Trace:
        """The :class:`Trace` of the recorded lane of ``state``, after its last step."""
        K, lane = state.K, self.lane
        a_av = np.full((K + 1, state.M), np.nan)
        a_av[:K] = state.lane("a_av", lane)
        return Trace(state.t_s, state.scenario.reference(state.t_s), state.lane("p_av", lane),
                     state.lane("v_av", lane), a_av, state.lane("p_hv", lane),
                     state.lane("v_hv", lane), self.tightening_m, self.slack_m, self.step_s,
                     tuple(self.status), tuple(self.solver_status))


def closed_loop_steps(scenario: Scenario, controller: MpcController, human: HumanModel,
                      loop: LoopSettings, rng: np.random.Generator,
                      recorders: Sequence[StepRecorder] = ()) -> Iterator[int]:
    """One closed loop as a generator: each ``next()`` runs step k (:meth:`ClosedLoop.step`,
    one lane, each step one timed :meth:`MpcController.solve`); its return value (the
    ``StopIteration.value``) is the :class:`Trace`. A failed step applies the fallback the
    controller returns; the human's random draws come from ``rng``; ``recorders`` see every
    step after the trace's. :func:`simulate` runs one loop, :func:`simulate_lockstep` several.
    """
    run = ClosedLoop(scenario, controller, loop, 1, alone=True)
    run.start(human, [rng])
    run.warm_up()
    trace = TraceRecorder(run.K)
    everyone = (trace, *recorders)
    for k in range(run.K):
        run.step(k, everyone)
        yield k
    return trace.trace(run.state)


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


def simulate(scenario: Scenario, controller: MpcController, human: HumanModel,
             loop: LoopSettings, seed: int = 0,
             recorders: Sequence[StepRecorder] = ()) -> Trace:
    """Run one scenario in closed loop with one controller; the human's draws from ``seed``;
    ``recorders`` (:class:`StepRecorder`) see every step besides the trace's."""
    steps = closed_loop_steps(scenario, controller, human, loop, np.random.default_rng(seed),
                              recorders)
    return simulate_lockstep({"run": steps})["run"]


