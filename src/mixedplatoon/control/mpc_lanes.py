"""One controller stepping many independent closed loops at once (the Monte Carlo's lanes)."""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from mixedplatoon.control.mpc import STATELESS_SOLVERS, MpcController
from mixedplatoon.control.mpc_records import Plan, StepStatus, measured_views
from mixedplatoon.core.casadi_util import Bound


class _LaneStep:
    """One step of every lane as arrays (lane first): the solutions (blocks of
    :attr:`MpcController.solution`), the plan function's outputs (bound to the function mapped
    over the lanes, which reads the lanes' parameters ``theta``), and the plans of the lanes
    that :meth:`MpcController.solve` made."""

    def __init__(self, controller: MpcController, mapped: ca.Function, theta: np.ndarray):
        n, problem = theta.shape[0], controller.problem
        n_x = problem.n_x
        self.solution = np.zeros((n, controller.solution.size))
        self.x, self.lam_x = self.solution[:, :n_x], self.solution[:, n_x:2 * n_x]
        self.lam_g = self.solution[:, 2 * n_x:]
        self.solver_status = [""] * n
        self.rollout = Bound.bind(
            mapped, args={"a": np.zeros((n, problem.n_acc)), "theta": theta},
            res={name: np.zeros((n, *values.shape))
                 for name, values in controller.plan_fn.res.items()})
        self.solved: dict[int, Plan] = {}


class MpcLanes:
    """One controller's steps for ``n`` independent closed loops at once (lanes).

    Each step, every lane's problem goes to the controller's solver in turn (its parameters
    copied into :attr:`MpcController.theta`), and the plans of all lanes are rolled out and
    checked in one call of the plan function mapped over the lanes (a map evaluates the same
    function once per lane, so a lane's rollout is the one :meth:`MpcController.solve` makes).
    A lane whose solve fails, or whose plan fails the bound check, is solved again by
    :meth:`MpcController.solve`, which makes the recovery and fallback decisions: the solver
    being stateless (:data:`STATELESS_SOLVERS`), its first attempt repeats the failed one
    exactly. Every lane thus gets the plan that :meth:`~MpcController.solve` gives its loop.
    With a solver that keeps state there is a single lane and every step is
    :meth:`~MpcController.solve` (the caller resets the solver before each run); so it is for
    every lane with ``alone`` (the traced closed loop's way, whose step time is the solve's).
    Each lane's :meth:`~MpcController.solve` is timed (``time.perf_counter``, the call alone):
    :attr:`solve_s` (s; NaN for a lane solved with the others).

    State: the lanes' parameters :attr:`theta` (lane, parameter), written by each
    :meth:`step` (the measurements it is given, the GP terms of each lane's previous plan);
    this step's and the previous step's plans, as arrays (:meth:`plan` makes one lane's
    :class:`Plan`). After a step, :attr:`first_acceleration` (lane, AV) holds the accelerations
    to apply, :attr:`failed` whether the lane's step fell back and :attr:`hv_slack_m` its plan's
    HV gap shortfall (m; above ``feasibility_tol``: the HV constraint needed slack).
    """

    def __init__(self, controller: MpcController, n: int, alone: bool = False):
        self.controller, self.n = controller, n
        self.fast = controller.settings.solver in STATELESS_SOLVERS
        self.alone = alone or not self.fast
        if n < 1 or not (self.fast or n == 1):
            raise ValueError(f"{n} lanes for solver {controller.settings.solver!r}: expected 1 "
                             f"lane, or any number >= 1 for one of {STATELESS_SOLVERS} (a "
                             "solver without state between solves)")
        problem = controller.problem
        slices = problem.layout.slices
        # the controller's parameters in every lane: its static ones (the conformal q_j) stay
        self.theta = np.repeat(controller.theta[None, :], n, axis=0)
        self._measured = measured_views(self.theta, slices)
        self._gp = (self.theta[:, slices["gp_mean"].start: slices["gp_spread"].stop]
                    if controller.use_gp else None)
        mapped = controller.plan_fn.function.map(n, "serial")
        self._steps = (_LaneStep(controller, mapped, self.theta),
                       _LaneStep(controller, mapped, self.theta))
        # Where the accelerations (AV-major, as the plan function takes them) sit in x.
        self._a_index = problem.accelerations(np.arange(problem.n_x, dtype=np.float64)
                                              ).ravel().astype(np.intp)
        self.first_acceleration = np.zeros((n, controller.n_av))
        self.failed = np.zeros(n, dtype=bool)
        self.hv_slack_m = np.zeros(n)
        self.solve_s = np.full(n, np.nan)
        self._k = 0

    def start(self) -> None:
        """New runs in every lane: the next step has no previous plans (zero GP terms)."""
        self._k = 0

    def plan(self, lane: int, previous: bool = False) -> Plan | None:
        """Lane ``lane``'s plan of the last step (of the step before it with ``previous``),
        as :meth:`MpcController.solve` returned it; None before the first step."""
        k = self._k - 1 - previous
        if k < 0:
            return None
        step = self._steps[k % 2]
        if lane in step.solved:
            return step.solved[lane]
        c = self.controller
        return c._assemble({name: values[lane] for name, values in step.rollout.res.items()},
                           step.x[lane].copy(), StepStatus.OK, step.solver_status[lane],
                           c.settings.horizon_steps, step.lam_x[lane].copy(),
                           step.lam_g[lane].copy())

    def step(self, k: int, states) -> None:
        """Step k of every lane, measured in ``states`` (the loop's
        :class:`~mixedplatoon.sim.simulation.PlatoonLanes`): ``states.measured(k)`` holds the fields
        of every lane's :class:`Measurement` as arrays (lane first, in the order of the fields;
        broadcast over the lanes where the same), read unless every lane goes alone;
        ``states.measurement(k, lane)`` gives one lane's, asked for only when the lane goes to
        :meth:`MpcController.solve`."""
        step, previous = self._steps[self._k % 2], self._steps[(self._k + 1) % 2]
        step.solved = {}
        if self.alone:
            alone = range(self.n)
        else:
            for view, values in zip(self._measured, states.measured(k)):
                view[...] = values
            if self._gp is not None:
                self._set_gp_terms(previous if self._k > 0 else None)
            alone = self._solve_lanes(step)
            N = self.controller.settings.horizon_steps
            self.first_acceleration[:] = step.rollout.args["a"].reshape(self.n, -1, N)[:, :, 0]
            self.failed[:] = False
            self.hv_slack_m[:] = step.rollout.res["hv_shortfall"][:, 0]
            self.solve_s[:] = np.nan
        self._k += 1
        solve = self.controller.solve
        for lane in alone:
            meas, before = states.measurement(k, lane), self.plan(lane, previous=True)
            started = time.perf_counter()
            plan = solve(meas, None if before is None else before.gp_next, before)
            self.solve_s[lane] = time.perf_counter() - started
            step.solved[lane] = plan
            self.first_acceleration[lane] = plan.a_av_mps2[:, 0]
            self.failed[lane] = plan.failed
            self.hv_slack_m[lane] = plan.hv_slack_m

    def _set_gp_terms(self, previous: _LaneStep | None) -> None:
        """Each lane's GP terms: its previous plan's ``gp_next`` (zero where there is none)."""
        gp = self._gp
        if previous is None:
            gp[:] = 0.0
            return
        r = previous.rollout.res
        gp[:] = r["gp"]
        gp[~np.isfinite(r["gp_sum"][:, 0])] = 0.0
        for lane, plan in previous.solved.items():
            gp[lane] = 0.0 if plan.gp_next is None else plan.gp_next.values

    def _solve_lanes(self, step: _LaneStep) -> list[int]:
        """Every lane's problem solved and its plan rolled out; the lanes left to
        :meth:`MpcController.solve` (a failed solve, or a plan off its bounds)."""
        c = self.controller
        theta, solution, statuses = c.theta, c.solution, step.solver_status
        alone = []
        for lane, (theta_lane, solution_lane) in enumerate(zip(self.theta, step.solution)):
            theta[:] = theta_lane
            success, statuses[lane] = c._run_solver()
            if success:
                solution_lane[:] = solution
            else:
                alone.append(lane)
        np.take(step.x, self._a_index, axis=1, out=step.rollout.args["a"])
        step.rollout()
        off = step.rollout.res["violation"][:, 0] > c.settings.feasibility_tol
        if off.any():
            alone = sorted(set(alone).union(np.flatnonzero(off).tolist()))
        return alone
