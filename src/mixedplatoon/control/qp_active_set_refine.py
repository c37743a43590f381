"""The dual active-set QP solver's accuracy: the active set's KKT residuals at the iterate
and their iterative refinement (with ``K0``'s factor and ``S``, or a factorised active-set KKT
matrix), and a step computed from that KKT matrix where ``S``'s rounding spoils it,
:mod:`mixedplatoon.control.qp_active_set`'s doc, *Numerics*. :class:`Refinement` is a part of
the solve (:class:`mixedplatoon.control.qp_active_set_iterations.Solve`), whose iterate, active set
and constraint values it reads."""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from mixedplatoon.control.qp_active_set_schur import factor_kkt, kkt_matrix

#: Residuals at most this fraction of their terms' scale (and active constraints within this
#: fraction of their tolerance) need no refinement.
RESIDUAL_RATIO = 1e-12
ACTIVE_RESIDUAL_RATIO = 1e-2
#: A refinement with ``S`` that left more than this fraction of the residual it started from
#: is followed by one with a factorisation of the active set's KKT matrix.
SCHUR_CONTRACTION = 1e-3
#: ``Y v`` is one solve with ``K0``'s factor, not a product with the cached responses, where
#: ``Y`` has more than this many times the factor's entries (the two cost alike per entry).
SOLVE_COST_RATIO = 1.5


def at(values: np.ndarray | float, index: np.ndarray) -> np.ndarray | float:
    """``values[index]``, or the scalar ``values`` itself."""
    return values if isinstance(values, float) else values[index]



@dataclasses.dataclass
class Residuals:
    """The active set's KKT residuals at the iterate (module doc, *Numerics*)."""

    stationarity: np.ndarray     # (n_base,)  N lam - c - H x - A' y
    equality: np.ndarray         # (p,)       b - A x
    slack: np.ndarray            # (k,)       kappa lam_row + lam_bound - h s - c_s (released)
    active: np.ndarray           # (|W|,)     beta_a - n_a' x - coef s
    size: float                  # the largest residual as a multiple of its threshold



class Refinement:
    """The residuals and refinement of a solve (mixed into
    :class:`~mixedplatoon.control.qp_active_set_iterations.Solve`)."""

    def member_force(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``values`` of ``W``'s members by constraint id, their force ``N_W values`` on the
        base variables, and its sum per row of ``G`` (``z_lower - z_upper``)."""
        qp, W = self.qp, self.W
        z = np.zeros(qp.n_ids)
        z[W.ids[:W.size]] = values
        row_force = z[:qp.m] - z[qp.m:2 * qp.m]
        force = qp.G_base_T @ row_force + z[qp.x_lower_id:qp.x_upper_id] \
            - z[qp.x_upper_id:qp.slack_bound_id]
        return z, force, row_force

    def forces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`member_force` of the active multipliers."""
        return self.member_force(self.W.multipliers)

    def responses_times(self, values: np.ndarray) -> np.ndarray:
        """``Y values = K0^-1 [N_W values; 0]``: from the cached responses, or with one solve
        where ``W`` is so large that reading them costs more (:data:`SOLVE_COST_RATIO`)."""
        qp, W = self.qp, self.W
        if W.size * (qp.n_base + qp.p) <= SOLVE_COST_RATIO * qp.solve_cost:
            return W.Y @ values
        _, force, _ = self.member_force(values)
        return qp._k0.solve(np.concatenate([force, np.zeros(qp.p)]))

    def residuals(self) -> Residuals:
        """The KKT residuals of the active set at the iterate, and the largest as a multiple
        of its threshold (module doc, *Numerics*)."""
        qp, W, soft = self.qp, self.W, self.qp.soft
        x, mu = self.y[:qp.n_base], self.y[qp.n_base:]
        z, force, row_force = self.forces()
        stationarity = force - self.c_base - qp.H_base @ x - qp.A_base.T @ mu
        equality = self.b - qp.A_base @ x
        lam_row, lam_bound = z[soft.row], z[qp.slack_bound_id:]
        slack = np.where(self.released, qp.kappa * lam_row + lam_bound
                         - soft.hessian * self.s - self.c_slack, 0.0)
        active = -self.values()[W.ids[:W.size]]
        x_size = np.abs(x).max(initial=0.0)
        size = (np.abs(self.c_base).max(initial=0.0) + qp.norm_H * x_size
                + qp.norm_At * np.abs(mu).max(initial=0.0)
                + qp.norm_Gt * np.abs(row_force).max(initial=0.0)
                + np.abs(z[qp.x_lower_id:qp.slack_bound_id]).max(initial=0.0))
        slack_size = (np.abs(qp.kappa * lam_row) + np.abs(lam_bound)
                      + np.abs(soft.hessian * self.s) + np.abs(self.c_slack))
        equality_size = qp.norm_A * x_size + np.abs(self.b).max(initial=0.0)
        tiny = np.finfo(float).tiny
        ratios = [np.abs(stationarity).max(initial=0.0) / max(RESIDUAL_RATIO * size, tiny),
                  np.abs(equality).max(initial=0.0) / max(RESIDUAL_RATIO * equality_size, tiny),
                  (np.abs(slack) / np.maximum(RESIDUAL_RATIO * slack_size, tiny)).max(initial=0.0),
                  (np.abs(active) / (ACTIVE_RESIDUAL_RATIO
                                     * at(self.tolerances(), W.ids[:W.size]))).max(initial=0.0)]
        return Residuals(stationarity, equality, slack, active, float(max(ratios)))

    def refine(self) -> bool:
        """One step of iterative refinement of the iterate and ``W``'s multipliers on the
        active set's KKT system (module doc, *Numerics*): with the factor of ``K0`` and ``S``,
        or, after such a step that left more than :data:`SCHUR_CONTRACTION` of the residual
        (``S`` is too ill-conditioned for its rounding), with a factorisation of the active
        set's KKT matrix; a correction that does not reduce the residual is undone and the
        other kind tried. Whether the iterate changed (False: the residuals are at rounding
        level, or neither kind reduces them)."""
        res = self.residuals()
        self.residual, self.accurate = res.size, res.size <= 1.0
        if self.accurate:
            self.traveled, self.stale = self.size(), False
            return False
        W = self.W
        kinds = [self.schur_correction, self.direct_correction]
        if self.prefer_direct:
            kinds.reverse()
        for correction in kinds:
            saved = self.y.copy(), self.s.copy(), W.multipliers.copy()
            dy, ds, dlam = correction(res)
            self.y += dy
            self.s += ds
            W.lam[:W.size] += dlam
            size = self.residuals().size
            if size < res.size:
                self.prefer_direct = (correction == self.direct_correction
                                      or size > SCHUR_CONTRACTION * res.size)
                self.stale = True              # until a check finds it at rounding level
                return True
            self.y, self.s = saved[0], saved[1]
            W.lam[:W.size] = saved[2]
        return False

    def held_released(self) -> np.ndarray:
        """Positions in ``W`` of the members that a released slack enters."""
        held = self.W.slack[:self.W.size]
        members = np.flatnonzero(held >= 0)
        return members[self.released[held[members]]]

    def schur_correction(self, res: Residuals):
        """The correction ``(dy, ds, dlam)`` from the factor of ``K0`` and from ``S``."""
        qp, W, h = self.qp, self.W, self.qp.soft.hessian
        d = qp._k0.solve(np.concatenate([res.stationarity, res.equality]))
        held, members = W.slack[:W.size], self.held_released()
        slack_term = np.zeros(W.size)
        slack_term[members] = W.coef[members] * res.slack[held[members]] / h[held[members]]
        rhs = res.active - qp.products(d[:qp.n_base])[W.ids[:W.size]] - slack_term
        dlam = W.solve(rhs)
        ds = res.slack.copy()
        np.add.at(ds, held[members], W.coef[members] * dlam[members])
        return d + self.responses_times(dlam), np.where(self.released, ds / h, 0.0), dlam

    def direct_correction(self, res: Residuals):
        """The correction ``(dy, ds, dlam)`` from a factorisation of the active set's KKT
        matrix (:meth:`kkt_step`), or from ``S`` where that matrix is singular."""
        step = self.kkt_step(res.stationarity, res.slack, res.equality, -res.active)
        return self.schur_correction(res) if step is None else step

    def kkt_solver(self):
        """The factorised KKT matrix of the active set in the base variables, the released
        slacks, the equality and ``W``'s multipliers (a solve function, None where it is
        singular; kept while ``W`` and the released slacks stay the same)."""
        qp, W = self.qp, self.W
        released = np.flatnonzero(self.released)
        key = (W.ids[:W.size].tobytes(), released.tobytes())
        if self._kkt is not None and self._kkt[0] == key:
            return self._kkt[1]
        N = self.member_normals()                                   # (n_base, k)
        slack_column = {int(s): i for i, s in enumerate(released)}
        members = self.held_released()
        N_s = sp.csr_matrix((W.coef[members],
                             ([slack_column[int(s)] for s in W.slack[members]], members)),
                            shape=(len(released), W.size))
        D = sp.diags(qp.soft.hessian[released])
        kkt = kkt_matrix([[qp.H_base, None, qp.A_base.T, -N],
                          [None, D, None, -N_s],
                          [qp.A_base, None, None, None],
                          [-N.T, -N_s.T, None, None]], [qp.n_base, len(released), qp.p, W.size])
        self._kkt = key, factor_kkt(kkt)
        return self._kkt[1]

    def kkt_step(self, base: np.ndarray, slack: np.ndarray, equality: np.ndarray,
                 active: np.ndarray):
        """``(dy, ds, dlam)`` from the active set's KKT matrix (:meth:`kkt_solver`) with the
        right-hand side ``base`` (stationarity rows), ``slack`` (by slack; the released ones
        read), ``equality`` and ``active`` (``-N_W' dx - coef ds`` per member): ``dy`` the
        base variables and equality multipliers, ``ds`` the slacks; None where it is
        singular."""
        qp = self.qp
        solve = self.kkt_solver()
        released = np.flatnonzero(self.released)
        step = None if solve is None else solve(
            np.concatenate([base, slack[released], equality, active]))
        if step is None:
            return None
        nb, nr = qp.n_base, len(released)
        dx, ds_r = step[:nb], step[nb:nb + nr]
        dmu, dlam = step[nb + nr:nb + nr + qp.p], step[nb + nr + qp.p:]
        ds = np.zeros(len(self.s))
        ds[released] = ds_r
        return np.concatenate([dx, dmu]), ds, dlam

    def direct_direction(self, p: int, k_p: int, coef_p: float):
        """The step of adding ``p`` (its slack ``k_p`` with coefficient ``coef_p``, or -1)
        from the active set's KKT matrix: ``(z, ds, -r)``, None where it is singular."""
        qp = self.qp
        index, coef = qp.normal(p)
        rhs, slack_rhs = np.zeros(qp.n_base), np.zeros(len(self.s))
        rhs[index] = coef
        if k_p >= 0:
            slack_rhs[k_p] = coef_p
        return self.kkt_step(rhs, slack_rhs, np.zeros(qp.p), np.zeros(self.W.size))

    def member_normals(self) -> sp.csc_matrix:
        """The normals of ``W``'s members over the base variables, one column each."""
        qp, ids = self.qp, self.W.ids[:self.W.size]
        rows, cols, vals = [np.zeros(0, np.intp)], [np.zeros(0, np.intp)], [np.zeros(0)]
        for column, cid in enumerate(ids):
            index, coef = qp.normal(int(cid))
            rows.append(index)
            cols.append(np.full(len(index), column))
            vals.append(coef)
        return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(qp.n_base, len(ids)))
