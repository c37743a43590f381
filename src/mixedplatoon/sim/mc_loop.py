"""The Monte Carlo's loop: many seeds of one cell, stepped together, recording only metrics.

Seeds: a cell's runs are the seeds ``base_seed + 0 .. runs - 1``; run ``seed`` draws from
``numpy.random.default_rng(seed)`` and nothing else, and no solve of a run depends on another
run (a solver that keeps state is reset before each run; DAQP, the 2-AV platoon's, has none), so
a row depends on its seed only: rerun it alone, or batch the seeds in any way, and the row is
the same. The nominal MPC and the GP-MPC face the same draws for a seed (common random
numbers), and so do the cells of the p_def sweep.

The loop (:class:`LeanLoop`) is the closed loop's one step
(:meth:`mixedplatoon.sim.simulation.ClosedLoop.step`, which the traced loop
:func:`~mixedplatoon.sim.simulation.closed_loop_steps` runs too) for :data:`LANES` runs stepped
together, with a lean recorder (:class:`LeanCounts`) instead of the trace's: the same
measurements, the same plans (each lane's problem solved by the controller's solver, the plans
rolled out together, :class:`~mixedplatoon.control.mpc_lanes.MpcLanes`), the same plant (its lanes,
:func:`~mixedplatoon.sim.human.start_lanes`), on arrays allocated once per job, the runs' metrics
taken from them at the end. Its runs are those of :func:`~mixedplatoon.sim.simulation.simulate` to
the bit, however many lanes (``tests/test_monte_carlo.py``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mixedplatoon.control.mpc import STATELESS_SOLVERS, MpcController
from mixedplatoon.core.contract import SAFETY_RUN_COLUMNS
from mixedplatoon.core.provenance import atomic_outputs
from mixedplatoon.sim.metrics import eq18_cost
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.simulation import ClosedLoop, LoopSettings, PlatoonLanes


def step_ranges(steps: np.ndarray) -> str:
    """Sorted step indices as ranges: ``[3, 4, 5, 9]`` -> ``"3-5 9"``."""
    if len(steps) == 0:
        return ""
    breaks = np.flatnonzero(np.diff(steps) != 1)
    firsts = np.concatenate([[steps[0]], steps[breaks + 1]])
    lasts = np.concatenate([steps[breaks], [steps[-1]]])
    return " ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in zip(firsts, lasts))


def parse_step_ranges(text: str) -> list[int]:
    """The inverse of :func:`step_ranges`."""
    steps = []
    for part in str(text).split():
        first, _, last = part.partition("-")
        steps += range(int(first), int(last or first) + 1)
    return steps


#: Runs a Monte Carlo job steps together (:class:`LeanLoop`): enough to spread each step's
#: array operations and plan-function call over many runs (8 to 64 measured alike).
LANES = 32


class LeanCounts:
    """The lean loop's recorder: per lane, the steps that fell back (``failed``) and those whose
    plan needed HV-gap slack above ``feasibility_tol`` (``hv_slack``); the rest of a run's
    metrics are read from its states after the last step (:meth:`LeanLoop.row`)."""

    def __init__(self, n: int, feasibility_tol: float):
        self.tol = feasibility_tol
        self.failed = np.zeros(n, dtype=int)
        self.hv_slack = np.zeros(n, dtype=int)

    def record(self, k: int, run: ClosedLoop) -> None:
        self.failed += run.lanes.failed
        self.hv_slack += run.lanes.hv_slack_m > self.tol


class LeanLoop:
    """One scenario's closed loop under one controller, prepared once for many runs.

    The closed loop's step (:class:`~mixedplatoon.sim.simulation.ClosedLoop`) with the lean
    recorder (:class:`LeanCounts`), ``lanes`` runs at a time: the same states
    (:class:`~mixedplatoon.sim.simulation.PlatoonLanes`, one lane per run, allocated once per
    number of lanes), the same plans (the controller steps the lanes,
    :class:`~mixedplatoon.control.mpc_lanes.MpcLanes`), the same plants (the human's lanes). Every
    operation on a lane's numbers is the one its run alone makes, so a row does not depend on the
    lanes beside it. With a solver that keeps state between solves
    (:data:`~mixedplatoon.control.mpc.STATELESS_SOLVERS` names those that do not) runs go one at a
    time, each after a solver reset. The states of the last runs stay (:meth:`last`,
    :meth:`trace`).
    """

    def __init__(self, scenario: Scenario, controller: MpcController, loop: LoopSettings,
                 lanes: int = LANES):
        self.scenario, self.controller, self.loop = scenario, controller, loop
        self.lanes = lanes if controller.settings.solver in STATELESS_SOLVERS else 1
        self._groups: dict[int, ClosedLoop] = {}
        one = self._group(1).state
        self.K, self.M, self.pad, self.t_s = one.K, one.M, one.pad, one.t_s
        self.v_ref_trace = scenario.reference(self.t_s)[:self.K]
        self._last: PlatoonLanes | None = None

    def _group(self, n: int) -> ClosedLoop:
        """The closed loop of ``n`` runs stepped together (made once per ``n``)."""
        if n not in self._groups:
            self._groups[n] = ClosedLoop(self.scenario, self.controller, self.loop, n)
        return self._groups[n]

    def run(self, human, seed: int) -> dict[str, Any]:
        """One run with the human's draws from ``default_rng(seed)``: its row."""
        return self.run_lanes(human, [seed])[0]

    def run_many(self, human, seeds: Sequence[int]) -> list[dict[str, Any]]:
        """The rows of ``seeds`` (in order), :attr:`lanes` runs at a time (at most the
        human's ``max_lanes``: a SUMO human runs one at a time)."""
        seeds = [int(seed) for seed in seeds]
        width = min(self.lanes, getattr(human, "max_lanes", self.lanes))
        return [row for first in range(0, len(seeds), width)
                for row in self.run_lanes(human, seeds[first:first + width])]

    def run_lanes(self, human, seeds: Sequence[int]) -> list[dict[str, Any]]:
        """The runs of ``seeds`` stepped together (one lane each, at most :attr:`lanes`), each
        with the human's draws from ``default_rng(seed)``: their rows."""
        if not 1 <= len(seeds) <= self.lanes:
            raise ValueError(f"{len(seeds)} runs together: expected 1 .. {self.lanes}")
        run = self._group(len(seeds))
        if not run.lanes.fast:
            self.controller.reset_solver()
        run.start(human, [np.random.default_rng(seed) for seed in seeds])
        counts = LeanCounts(len(seeds), self.controller.settings.feasibility_tol)
        recorders = (counts,)
        for k in range(run.K):
            run.step(k, recorders)
        self._last = run.state
        return [self.row(seed, int(counts.failed[lane]), run.state, lane,
                         int(counts.hv_slack[lane])) for lane, seed in enumerate(seeds)]

    def row(self, seed: int, failed: int, state: PlatoonLanes, lane: int,
            hv_slack_steps: int = 0) -> dict[str, Any]:
        """Lane ``lane``'s run's metrics (:data:`~mixedplatoon.core.contract.SAFETY_RUN_COLUMNS`):
        gaps over every sample ``0 .. K`` (the final state included, as the closed-loop table
        takes them), the control cost of eq. (18) over the K steps (as
        :func:`mixedplatoon.sim.metrics.eq18_cost`); ``hv_slack_steps`` steps whose plan needed
        HV-gap slack above ``feasibility_tol`` (``infeasible``: at least one), ``overran``: the
        HV's position passed the last AV's at some sample."""
        s = self.controller.settings
        p_av, p_hv = state.lane("p_av", lane), state.lane("p_hv", lane)
        gap_hv = p_av[:, -1] - p_hv
        below = np.flatnonzero(gap_hv < s.gap_m)
        v, a = state.lane("v_av", lane)[:self.K], state.lane("a_av", lane)
        cost = eq18_cost(v, a, self.v_ref_trace, s)
        return {"seed": int(seed), "min_gap_hv": float(gap_hv.min()),
                "violation_steps": int(below.size), "any_violation": int(below.size > 0),
                "final_p_hv": float(p_hv[-1]), "control_cost": cost,
                "failed_steps": int(failed),
                "min_gap_av": (float(np.min(p_av[:, :-1] - p_av[:, 1:]))
                               if self.M > 1 else math.nan),
                "violated_steps": step_ranges(below),
                "hv_slack_steps": int(hv_slack_steps),
                "infeasible": int(hv_slack_steps > 0),
                "overran": int(bool(np.any(p_hv > p_av[:, -1])))}

    def last(self, name: str, lane: int = -1) -> np.ndarray:
        """Array ``name`` (:meth:`~mixedplatoon.sim.simulation.PlatoonLanes.lane`) of lane ``lane``
        of the last runs stepped together (by default the last run), samples first."""
        if self._last is None:
            raise ValueError("LeanLoop: no run yet")
        return self._last.lane(name, range(self._last.n)[lane])

    @property
    def p_av(self) -> np.ndarray:
        """The last run's AV positions (sample, AV)."""
        return self.last("p_av")

    @property
    def p_hv(self) -> np.ndarray:
        """The last run's HV positions."""
        return self.last("p_hv")

    @property
    def v_hv_pad(self) -> np.ndarray:
        """The last run's HV velocities, after :attr:`pad` values before t = 0."""
        return self.last("v_hv_pad")

    def trace(self, lane: int = -1) -> pd.DataFrame:
        """The states per sample (0 .. K) and the accelerations applied of lane ``lane`` of the
        last runs stepped together (by default the last run)."""
        p_av, v_av, a_av = (self.last(name, lane) for name in ("p_av", "v_av", "a_av"))
        p_hv, v_hv = self.last("p_hv", lane), self.last("v_hv", lane)
        cols = {"t": self.t_s}
        for m in range(self.M):
            cols.update({f"p_av{m + 1}": p_av[:, m], f"v_av{m + 1}": v_av[:, m],
                         f"a_av{m + 1}": np.append(a_av[:, m], np.nan)})
        cols.update(p_hv=p_hv, v_hv=v_hv, gap_hv=p_av[:, -1] - p_hv)
        return pd.DataFrame(cols)


def run_seeds(loop: LeanLoop, human, seeds: Sequence[int]) -> tuple[pd.DataFrame, float]:
    """Rows of ``seeds`` (in order) and the seconds the runs took (their loops only)."""
    started = time.perf_counter()
    rows = loop.run_many(human, seeds)
    return pd.DataFrame(rows, columns=list(SAFETY_RUN_COLUMNS)), time.perf_counter() - started


def write_rows(frame: pd.DataFrame, path: Path) -> None:
    """A batch's or cell's rows as CSV (every float to 15 significant digits)."""
    with atomic_outputs(path) as (tmp,):
        frame.to_csv(tmp, index=False, float_format="%.15g")
