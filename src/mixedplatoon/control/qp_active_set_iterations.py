"""The dual active-set QP solver's iterations (Goldfarb and Idnani's method on the
factorised ``K0``, :mod:`mixedplatoon.control.qp_active_set`'s doc): one solve's iterate, active set
and released slacks; the step of adding a violated constraint, its ratio tests (drop a member,
release a slack), the repair of a wrong-signed multiplier, and the answer."""

from __future__ import annotations

import collections
import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from mixedplatoon.control.qp_active_set_form import (
    INFEASIBLE,
    ITERATION_LIMIT,
    NON_FINITE,
    NUMERICAL_FAILURE,
    SOLVED,
    Solution,
)
from mixedplatoon.control.qp_active_set_phase_one import PHASE_ONE_MARGIN, phase_one
from mixedplatoon.control.qp_active_set_refine import ACTIVE_RESIDUAL_RATIO, Refinement, at
from mixedplatoon.control.qp_active_set_schur import ActiveSet

if TYPE_CHECKING:
    from mixedplatoon.control.qp_active_set import DualActiveSet

#: The feasibility tolerance's floor, relative to ``|n|' |x| + |beta|`` (1000 roundings).
ROUNDING_FLOOR = 1e3 * np.finfo(float).eps
#: Rounding's relative size (100 unit roundoffs): a curvature ``n_p' z`` at most this fraction
#: of the terms it is computed from (``n_p' K0^-1 n_p``, ``|s_wp|' |r|``, ``|K0^-1 n_p|``) is
#: zero (``n_p`` depends on ``W`` and the equalities), and ``n_p' K0^-1 n_p`` below
#: ``-NOISE |K0^-1 n_p|`` a negative one (the Hessian is not positive definite there).
NOISE = 100.0 * np.finfo(float).eps
#: Steps that added up to more than this many times the iterate's size (rounding beyond
#: RESIDUAL_RATIO) are followed by a refinement before a solution is returned.
TRAVEL_RATIO = 1e3
#: A multiplier's rate at most this fraction of its natural scale counts as zero.
RATE_RATIO = 1e-10
#: Multipliers within this fraction of the multipliers' scale are ties of the ratio test.
MULTIPLIER_RATIO = 1e-12
#: Refinements in a row (without a constraint added) before an active violation is a failure.
MAX_REFINEMENTS = 5
#: A multiplier of the wrong sign by more than this fraction of the multipliers' scale, at the
#: end, is repaired (:meth:`Solve.repair`).
DUAL_RATIO = 1e-8
#: Repairs of a wrong-signed multiplier (:meth:`Solve.repair`) before a solve fails.
MAX_REPAIRS = 10
#: Repairs mid-run of the same constraint's multiplier before the solve fails as cycling.
MAX_CYCLE_REPAIRS = 3
#: A step whose members' rates (zero in exact arithmetic) exceed this fraction of the added
#: constraint's rate, and rounding (:data:`NOISE` of the step's terms), is computed again from
#: the active set's KKT matrix.
DIRECTION_RATIO = 1e-6


@dataclasses.dataclass
class Direction:
    """The step of adding constraint ``p``, per unit step: ``W``'s multipliers change by
    ``-r``, ``p``'s by ``+1``, the iterate by ``z`` (base variables, equality multipliers)
    and ``ds`` (slacks). ``s_wp`` and ``s_pp`` are ``p``'s column and diagonal of ``S``;
    ``schur_curvature = s_pp - s_wp' r`` (the pivot of ``S``'s inverse when ``p`` joins);
    ``rate`` is ``p``'s value change along ``z``, the curvature ``n_p' z`` (the same in exact
    arithmetic; computed from ``z``, it is the rate at which the step actually satisfies
    ``p``)."""

    r: np.ndarray
    s_wp: np.ndarray
    s_pp: float
    schur_curvature: float
    z: np.ndarray
    ds: np.ndarray
    rate: float
    size: float              # a bound on the step's largest entry (|y_p| + |r|' |y_W|)



class Solve(Refinement):
    """One solve: the vectors, the iterate (base variables with equality multipliers, and
    slacks), the released slacks and the active set."""

    def __init__(self, qp: DualActiveSet, c, b, h_l, h_u, x_l, x_u):
        soft = qp.soft
        if np.any(x_l[soft.variable] != 0.0) or np.any(np.isfinite(x_u[soft.variable])) \
                or np.any(np.isfinite(h_u[soft.row])):
            raise ValueError("dual_active_set: a slack's bounds or its row's upper bound "
                             "changed since set-up; expected [0, inf) and no upper bound")
        self.qp = qp
        self.c_base, self.b = np.asarray(c[qp.base], float), np.asarray(b, float)
        self.c_slack = c[soft.variable]
        nu = qp.row_norm
        self.bounds = np.concatenate([h_l / nu, -h_u / nu, x_l[qp.base], -x_u[qp.base],
                                      np.zeros(len(soft.variable))])   # beta of each id
        self.max_bound = np.abs(self.bounds[np.isfinite(self.bounds)]).max(initial=0.0)
        # A slack paid to grow (c_s < 0) starts off its bound (module doc, *Soft rows*).
        self.released = self.c_slack < 0
        self.y = qp.unconstrained(c, b)
        self.s = np.where(self.released, -self.c_slack / soft.hessian, 0.0)
        self.n_released = int(np.count_nonzero(self.released))
        self.any_released = self.n_released > 0
        self.no_slack_step = qp.no_slack_step
        # How far the iterate has come (the unconstrained point's size, then each step's):
        # its rounding is at most that much times eps (module doc, *Numerics*).
        self.traveled = self.size()
        self.W = ActiveSet(qp.n_base + qp.p)
        self.iterations = 0
        self.prefer_direct = False      # refine with the KKT matrix's factor first
        self.stale = False              # the iterate is off the active set's KKT point
        self.accurate, self.residual = True, 0.0     # the last refinement's check
        self.repaired = collections.Counter()        # mid-run repairs per constraint id
        self._kkt = None                # (key, solve) of the active set's KKT matrix

    # --- the constraints at the iterate ------------------------------------------------------
    def values(self) -> np.ndarray:
        """``n_a' x - beta_a`` of every constraint id (released slacks included)."""
        v = self.change(self.y[:self.qp.n_base], self.s)
        v[self.qp.slack_bound_id:][~self.released] = np.inf      # slacks held at zero
        v -= self.bounds
        return v

    def change(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        """``n_a' x`` of every constraint id with the released slacks' terms of ``s`` (the
        held slacks' are left out)."""
        qp = self.qp
        v = qp.products(x)
        if self.any_released:
            released = np.flatnonzero(self.released)
            rows = qp.soft.row[released]
            v[rows] += qp.kappa[released] * s[released]
            v[qp.m + rows] -= qp.kappa[released] * s[released]
            v[qp.slack_bound_id + released] = s[released]
        return v

    def size(self) -> float:
        """The iterate's largest entry (base variables, equality multipliers, slacks)."""
        return max(np.abs(self.y).max(initial=0.0), np.abs(self.s).max(initial=0.0))

    def traveled_far(self) -> bool:
        """Whether the steps so far were long enough, against the iterate, for their
        rounding to exceed the residuals' thresholds (:data:`TRAVEL_RATIO`)."""
        return self.traveled > TRAVEL_RATIO * max(self.size(), np.finfo(float).tiny)

    def tolerances(self) -> np.ndarray | float:
        """The violation accepted of every constraint id (module doc, *Numerics*): ``tol``
        itself (a scalar) where a bound on every floor shows none exceeds it."""
        qp, s = self.qp, np.abs(self.s)
        x = np.abs(self.y[:qp.n_base])
        x_size = max(x.max(initial=0.0), s.max(initial=0.0))
        if ROUNDING_FLOOR * (qp.max_l1_norm * x_size + self.max_bound) <= qp.tol:
            return float(qp.tol)
        size = qp.products(x, absolute=True)
        size[qp.soft.row] += qp.kappa * s
        size[qp.m + qp.soft.row] += qp.kappa * s
        size[qp.slack_bound_id:] = s
        return np.maximum(qp.tol, ROUNDING_FLOOR * (size + np.abs(self.bounds)))

    def value(self, cid: int) -> float:
        index, coef = self.qp.normal(cid)
        v = coef @ self.y[index] - self.bounds[cid]
        k, kappa = self.qp.slack_of(cid)
        return v + kappa * self.s[k] if k >= 0 and self.released[k] else v

    def schur_column(self, p: int) -> tuple[np.ndarray, float]:
        """``n_a' K^-1 n_p`` for the members ``a`` of ``W``, and for ``p`` itself, in the space
        of the base variables and the released slacks (``K0`` is symmetric, so the members'
        cached responses give the column)."""
        qp, W = self.qp, self.W
        index, coef = qp.normal(p)
        column = coef @ W.Y[index, :] if len(index) else np.zeros(W.size)
        s_pp = coef @ qp.response(p)[index] if len(index) else 0.0
        k, kappa = qp.slack_of(p)
        if k >= 0 and self.released[k]:
            h = qp.soft.hessian[k]
            column = column + np.where(W.slack[:W.size] == k, kappa * W.coef[:W.size] / h, 0.0)
            s_pp += kappa * kappa / h
        return column, s_pp

    # --- the iteration -----------------------------------------------------------------------
    def run(self) -> Solution:
        try:
            return self.iterate()
        except np.linalg.LinAlgError as error:       # S singular: dependent members
            return self.failure(f"{NUMERICAL_FAILURE}: {error} (Schur complement of "
                                f"{self.W.size} active constraints)")

    def iterate(self) -> Solution:
        W, refinements, repairs = self.W, 0, 0
        while True:
            violation = -self.values()
            tolerance = self.tolerances()
            if not isinstance(tolerance, float):
                excess = violation - tolerance
                p = int(np.argmax(np.where(excess > 0, violation, -np.inf)))
            else:                              # one tolerance: the most violated is first
                p = int(np.argmax(violation))  # (a NaN, if there is one)
            if np.isnan(violation[p]):
                return self.failure(NON_FINITE)
            members = W.ids[:W.size]
            drifted = np.any(np.abs(violation[members])
                             > ACTIVE_RESIDUAL_RATIO * at(tolerance, members))
            done = violation[p] <= at(tolerance, p)
            stuck = not done and p in W        # an active constraint reads as violated
            # Refine where an active constraint drifted off its bound or reads as violated, a
            # repair left the iterate off the active set's KKT point, or the iterate came so
            # far that its rounding may exceed the residuals' thresholds.
            check = drifted or stuck or self.stale or (done and self.traveled_far())
            if drifted or stuck:
                # the steps' rounding exceeds the tolerances: S is ill-conditioned, so solves
                # with it are by LU from here on (backward stable, unlike the kept inverse)
                W.by_lu = True
            if check and refinements < MAX_REFINEMENTS and self.refine():
                refinements += 1
                continue
            if done and check and not self.accurate:
                return self.failure(f"{NUMERICAL_FAILURE}: KKT residuals {self.residual:.1e} "
                                    f"times their thresholds after {refinements} refinements")
            if done:
                wrong, worst, z = self.wrong_sign()
                if wrong is None:
                    return self.solution(z)
                if repairs == MAX_REPAIRS:
                    return self.failure(f"{NUMERICAL_FAILURE}: a multiplier of {worst:.2e} "
                                        f"has the wrong sign after {repairs} repairs")
                repairs += 1
                refinements, self.prefer_direct = 0, False
                self.repair(*wrong)
                continue
            if stuck:
                return self.failure(f"{NUMERICAL_FAILURE}: active constraint "
                                    f"{self.qp.describe(p)} violated by {violation[p]:.2e} "
                                    f"after {refinements} refinements")
            if refinements:
                # a refinement moved W's multipliers: one that it left with the wrong sign is
                # repaired before the next step (else the steps drop it without its force)
                wrong, worst, _ = self.wrong_sign()
                if wrong is not None:
                    self.iterations += 1
                    if self.iterations > self.qp.max_iter:
                        return self.failure(ITERATION_LIMIT)
                    cid = int(W.ids[wrong[1]]) if wrong[0] == "member" else -1
                    self.repaired[cid] += cid >= 0
                    if self.repaired[cid] > MAX_CYCLE_REPAIRS:
                        # the steps put it back each time: they cycle (rounding decides)
                        return self.failure(
                            f"{NUMERICAL_FAILURE}: {self.qp.describe(cid)} dropped "
                            f"{MAX_CYCLE_REPAIRS} times for a multiplier of the wrong sign "
                            f"({worst:.2e}) and added again: the steps cycle")
                    refinements, self.prefer_direct = 0, False
                    self.repair(*wrong)
                    continue
            refinements, self.prefer_direct = 0, False
            status = self.add(p)
            if status != SOLVED:
                return self.failure(status)

    def wrong_sign(self) -> tuple[tuple[str, int] | None, float, np.ndarray]:
        """The multiplier furthest below zero (by more than :data:`DUAL_RATIO` of the
        multipliers' scale): ``("member", position in W)`` or ``("slack", k)`` for a slack
        held at its bound, else None; its value; and the multipliers by constraint id."""
        qp, W = self.qp, self.W
        z = np.zeros(qp.n_ids)
        z[W.ids[:W.size]] = W.multipliers
        held = np.where(self.released, np.inf, self.c_slack - qp.kappa * z[qp.soft.row])
        scale = max(np.abs(W.multipliers).max(initial=0.0), np.abs(self.c_slack).max(initial=0.0),
                    np.abs(self.c_base).max(initial=0.0), np.finfo(float).tiny)
        member = int(np.argmin(W.multipliers)) if W.size else -1
        slack = int(np.argmin(held)) if len(held) else -1
        worst_member = W.lam[member] if W.size else 0.0
        worst_slack = held[slack] if len(held) else 0.0
        worst = min(worst_member, worst_slack)
        if worst >= -DUAL_RATIO * scale:
            return None, worst, z
        kind = ("member", member) if worst_member <= worst_slack else ("slack", slack)
        return kind, worst, z

    def repair(self, kind: str, which: int) -> None:
        """Restore dual feasibility that rounding lost (module doc, *Numerics*): drop the
        member, or release the slack, whose multiplier has the wrong sign; the refinements
        that follow move the iterate to the reduced active set's minimiser."""
        if kind == "member":
            self.W.remove(which)
        else:
            self.release(which)
        self.stale = True

    def add(self, p: int) -> str:
        """Steps until constraint ``p`` holds (then it joins ``W``), dropping a member whose
        multiplier reaches zero or releasing a slack on the way (Goldfarb and Idnani's inner
        loop)."""
        qp, W, lam_p = self.qp, self.W, 0.0
        p_slack, p_coef = qp.slack_of(p)
        y_p = qp.response(p)
        y_p_size = float(np.abs(y_p).max(initial=0.0))
        while True:
            self.iterations += 1
            if self.iterations > qp.max_iter:
                return ITERATION_LIMIT
            d = self.direction(p, y_p, y_p_size)
            if d.s_pp < -NOISE * y_p_size:
                return (f"{NUMERICAL_FAILURE}: negative curvature along {qp.describe(p)} "
                        "(the Hessian is not positive definite on the equalities' null space)")
            step = self.step(p, lam_p, d, y_p_size, strict=True)
            if not np.isfinite(step[0]):
                status, step = self.unbounded_step(p, lam_p, d, y_p_size)
                if status:
                    return status
            t, kind, which, independent = step
            self.move(t, d, independent, lam_p)
            lam_p += t
            if kind == "full":
                W.append(p, lam_p, p_slack, p_coef, d.s_wp, d.s_pp, y_p, d.r, d.schur_curvature,
                         y_p_size)
                return SOLVED
            if kind == "release":
                self.release(which)
            else:
                # a member dropped with a multiplier off zero takes its force with it
                self.stale = self.stale or abs(W.lam[which]) > self.ties(lam_p)
                W.remove(which)

    def direction(self, p: int, y_p: np.ndarray, y_p_size: float) -> Direction:
        """The step of adding ``p`` (``y_p``: its response, of largest entry ``y_p_size``)
        with the current ``W``."""
        qp, W, h = self.qp, self.W, self.qp.soft.hessian
        s_wp, s_pp = self.schur_column(p)
        r = W.solve(s_wp)
        z = y_p - self.responses_times(r) if W.size else y_p
        k_p, coef_p = qp.slack_of(p)
        ds = self.no_slack_step
        if self.any_released:
            moved = self.held_released()
            held = W.slack[moved]
            ds = np.zeros(len(self.s))
            np.add.at(ds, held, -r[moved] * W.coef[moved] / h[held])
            if k_p >= 0 and self.released[k_p]:
                ds[k_p] += coef_p / h[k_p]
        x = z[:qp.n_base]
        if W.size:
            # the members' rates along the step are zero in exact arithmetic: where S's
            # rounding leaves them off, the step is the active set's KKT matrix's (module doc,
            # *Numerics*)
            v = self.change(x, ds)
            off = np.abs(v[W.ids[:W.size]]).max()
            noise = NOISE * (y_p_size + np.abs(r) @ W.sizes[:W.size])
            if off > max(DIRECTION_RATIO * abs(v[p]), noise):
                step = self.direct_direction(p, k_p, coef_p)
                if step is not None:
                    z, ds, minus_r = step
                    r, x = -minus_r, z[:qp.n_base]
                    v = self.change(x, ds)
            rate = v[p]
        else:
            index, coef = qp.normal(p)
            rate = coef @ x[index] + (coef_p * ds[k_p] if k_p >= 0 else 0.0)
        size = y_p_size + np.abs(r) @ W.sizes[:W.size]
        if self.any_released:
            size += np.abs(ds).max(initial=0.0)
        return Direction(r, s_wp, s_pp, s_pp - s_wp @ r, z, ds, float(rate), float(size))

    def step(self, p: int, lam_p: float, d: Direction, y_p_size: float, strict: bool
             ) -> tuple[float, str, int, bool]:
        """The step length, what ends it: ``full`` (``p`` holds), ``drop`` (member ``which``
        leaves) or ``release`` (slack ``which``), and whether ``n_p`` is independent of ``W``
        and the equalities (else the step moves the multipliers only); ``inf`` when nothing
        ends it. ``strict`` applies the thresholds of the module doc, else any positive
        curvature or rate counts. With as many members as the space has dimensions (base
        variables and released slacks, less the equalities), ``n_p`` depends on them."""
        qp, W = self.qp, self.W
        room = qp.n_base + self.n_released - qp.p - W.size
        floor = (NOISE * (abs(d.s_pp) + np.abs(d.s_wp) @ np.abs(d.r) + y_p_size)
                 if strict else 0.0)
        independent = room > 0 and d.rate > floor
        full = max(-self.value(p), 0.0) / d.rate if independent else np.inf
        scale = RATE_RATIO * np.sqrt(max(d.s_pp, 0.0)) if strict else 0.0
        drop, member = self.drop_step(d.r, scale, lam_p)
        release, slack = self.release_step(d.r, scale, p, lam_p)
        t, kind, which = min((full, "full", -1), (drop, "drop", member),
                             (release, "release", slack), key=lambda option: option[0])
        return t, kind, which, independent

    def unbounded_step(self, p, lam_p, d, y_p_size) -> tuple[str, tuple[float, str, int]]:
        """No step satisfies ``p``: infeasible if the phase-one problem confirms it, else the
        step without thresholds, else a numerical failure (status, or "" and the step)."""
        violation = phase_one(self.qp, self.bounds, self.b)
        if violation > PHASE_ONE_MARGIN * self.qp.tol:
            return INFEASIBLE, (np.inf, "", -1, False)
        step = self.step(p, lam_p, d, y_p_size, strict=False)
        if np.isfinite(step[0]):
            return "", step
        return (f"{NUMERICAL_FAILURE}: no step satisfies {self.qp.describe(p)}, yet the "
                f"phase-one problem is feasible (largest violation {violation:.1e})"), step

    def rising(self, rate: np.ndarray, scale: float) -> np.ndarray:
        """Positions in ``W`` whose ``rate`` is positive: above ``scale / sqrt(S_ii)``
        (:data:`RATE_RATIO` of its natural scale ``sqrt(s_pp / S_ii)``; ``scale`` 0: above
        zero)."""
        candidate = np.flatnonzero(rate > 0.0)
        if scale and len(candidate):
            S_ii = self.W.S.diagonal()[candidate]
            candidate = candidate[rate[candidate] * np.sqrt(S_ii) > scale]
        return candidate

    def drop_step(self, r, scale, lam_p) -> tuple[float, int]:
        """The step at which an active multiplier reaches zero, and its position in ``W``: a
        two-pass ratio test (module doc, *Numerics*); ``scale`` as in :meth:`rising`."""
        W = self.W
        candidate = self.rising(r, scale)
        if not len(candidate):
            return np.inf, -1
        lam = np.maximum(W.lam[candidate], 0.0)
        rate = r[candidate]
        if len(candidate) == 1:
            return float(lam[0] / rate[0]), int(candidate[0])
        limit = np.min((lam + self.ties(lam_p)) / rate)
        within = np.flatnonzero(lam <= limit * rate)
        q = within[np.argmax(rate[within] * np.sqrt(W.S.diagonal()[candidate[within]]))]
        return float(lam[q] / rate[q]), int(candidate[q])

    def release_step(self, r, scale, p, lam_p) -> tuple[float, int]:
        """The step at which a slack's bound multiplier ``c_s - kappa lam`` reaches zero (its
        row's multiplier grows to ``c_s / kappa``), and that slack. Along the step ``W``'s
        multipliers change by ``-r``, the added constraint ``p``'s by ``+1``; ``scale`` as in
        :meth:`rising`."""
        qp, W = self.qp, self.W
        best, slack = np.inf, -1
        if self.n_released == len(self.released):       # none held at its bound
            return best, slack
        k_p, coef_p = qp.slack_of(p) if p < qp.m else (-1, 0.0)
        if k_p >= 0 and not self.released[k_p]:
            best, slack = max(self.c_slack[k_p] / coef_p - lam_p, 0.0), k_p
        # members' slacks (a released slack's bound member has its slack released too)
        held = W.slack[:W.size]
        candidate = self.rising(np.where(held >= 0, -r, 0.0), scale) if held.max(initial=-1) >= 0 \
            else held[:0]
        candidate = candidate[~self.released[held[candidate]]]
        if len(candidate):
            k = held[candidate]
            steps = (np.maximum(self.c_slack[k] / W.coef[candidate] - W.lam[candidate], 0.0)
                     / -r[candidate])
            q = int(np.argmin(steps))
            if steps[q] < best:
                best, slack = float(steps[q]), int(k[q])
        return best, slack

    def ties(self, lam_p: float) -> float:
        """Multipliers within this of each other (or of zero) are ties (module doc)."""
        return MULTIPLIER_RATIO * max(np.abs(self.W.multipliers).max(initial=0.0), lam_p)

    def move(self, t: float, d: Direction, primal: bool, lam_p: float) -> None:
        """The step of length ``t`` along ``d``: ``W``'s multipliers by ``-t r`` (those
        within the ratio test's ties of zero end at zero), the added constraint's by ``t``
        (by the caller; ``lam_p`` is its multiplier before), the equality multipliers and,
        with ``primal``, the iterate (where ``n_p`` depends on ``W`` the primal direction is
        zero but for rounding)."""
        W, nb = self.W, self.qp.n_base
        self.traveled += abs(t) * d.size
        if primal:
            self.y += t * d.z
            if self.any_released:
                self.s += t * d.ds
        else:
            self.y[nb:] += t * d.z[nb:]
        if W.size:
            lam = W.multipliers
            lam -= t * d.r
            negative = lam < 0.0
            if negative.any():
                lam[negative & (lam >= -self.ties(lam_p + t))] = 0.0

    def release(self, k: int) -> None:
        """Slack ``k`` leaves its bound: the members it enters see it through ``1/h``."""
        self.released[k] = self.any_released = True
        self.n_released += 1
        self.s[k] = 0.0
        W = self.W
        holds = np.flatnonzero(W.slack[:W.size] == k)
        W.add_to_schur(holds, W.coef[holds], self.qp.soft.hessian[k])

    # --- results -----------------------------------------------------------------------------
    def solution(self, z: np.ndarray) -> Solution:
        """The solution in the QP's terms (``z``: the multipliers by constraint id)."""
        qp, W = self.qp, self.W
        held = np.where(self.released, z[qp.slack_bound_id:],
                        self.c_slack - qp.kappa * z[qp.soft.row])
        x = np.zeros(qp.n)
        x[qp.base], x[qp.soft.variable] = self.y[:qp.n_base], self.s
        z_x = np.zeros(qp.n)
        z_x[qp.base] = z[qp.x_upper_id: qp.slack_bound_id] - z[qp.x_lower_id: qp.x_upper_id]
        # a slack's bound multiplier: c_s - kappa lam_row while held at zero, else its own
        z_x[qp.soft.variable] = -held
        z_rows = (z[qp.m: 2 * qp.m] - z[:qp.m]) / qp.row_norm
        return Solution(SOLVED, x, self.y[qp.n_base:].copy(), z_rows, z_x, self.iterations,
                        W.size)

    def failure(self, status: str) -> Solution:
        return Solution(status, None, None, None, None, self.iterations, self.W.size)
