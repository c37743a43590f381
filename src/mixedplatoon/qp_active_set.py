"""A dual active-set QP solver on a sparse KKT matrix factorised once (solver ``dual_active_set``).

The problem, with a constant Hessian and constant constraint matrices, and vectors that change
from one solve to the next::

    min 1/2 x'Hx + c'x   s.t.   A x = b,   h_l <= G x <= h_u,   x_l <= x <= x_u

The method is Goldfarb and Idnani's (Math. Programming 27, 1983): start at the minimiser of the
equality-constrained problem, add the most violated inequality, move primal and dual variables
until it holds, dropping an active constraint whose multiplier reaches zero on the way; repeat
until nothing is violated. Every step solves with the KKT matrix of the active set, written as
a Schur complement on the *equality-constrained* KKT matrix::

    K0 = [H  A']      factorised once (sparse LU): its factor is the only sparse work per step
         [A  0 ]      besides one solve for the unconstrained point.

For an active set ``W`` the responses ``y_a = K0^-1 [n_a; 0]`` of the constraint normals
``n_a`` are cached for the run (the matrices do not change), and the Schur complement
``S = [n_a' y_b]`` is a small dense matrix of ``|W|`` rows. So a step costs one sparse solve
plus work in ``|W|``, not a factorisation of the whole KKT system: on the MPC's AV x time
grid a sparse factorisation grows like ``n_av * N^2`` while ``N < n_av``, a solve only like
the factor's size.

**Soft rows.** A variable ``s`` that appears in one inequality row only, with coefficient
``kappa > 0``, a lower bound on that row and none above, a diagonal Hessian entry ``h > 0``, no
other Hessian or equality entry, and bounds ``[0, inf)`` is a slack of that row (the MPC's gap
slacks, with the L1 + L2 penalty ``l1 s + l2 s^2``). Slacks are kept out of ``K0`` (their
bound ``s >= 0`` is active from the start, with multiplier ``c_s - kappa lam_row >= 0``); a slack
is *released* into the problem when its row's multiplier reaches ``c_s / kappa``, after which
its row and bound see it through the diagonal ``1/h``. Without this, each of the many slacks
would be a constraint to add at every step.

Multipliers follow CasADi's convention (``grad f + A' y + G' z + z_x = 0``; a multiplier is
positive where an upper bound is active, negative at a lower bound).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

#: Statuses of :meth:`DualActiveSet.solve`.
SOLVED = "solved"
INFEASIBLE = "infeasible"
ITERATION_LIMIT = "iteration limit"
#: A factor's smallest pivot at most this fraction of its largest: the matrix is singular.
SINGULAR_PIVOT_RATIO = 1e-13


@dataclasses.dataclass(frozen=True)
class SoftRows:
    """The slacks found by :func:`soft_rows`: variable, row, coefficient, Hessian entry."""

    variable: np.ndarray     # (k,) index of the slack in x
    row: np.ndarray          # (k,) its inequality row
    kappa: np.ndarray        # (k,) its coefficient in that row (> 0)
    hessian: np.ndarray      # (k,) its diagonal Hessian entry (> 0)


def soft_rows(H: sp.spmatrix, A: sp.spmatrix, G: sp.spmatrix, x_l: np.ndarray,
              x_u: np.ndarray, h_u: np.ndarray) -> SoftRows:
    """The variables that are slacks of one inequality row each (module doc, *Soft rows*).

    ``H`` is the full symmetric Hessian; ``x_l, x_u, h_u`` the bounds whose pattern (which are
    finite) holds for every solve.
    """
    H, A, G = sp.csc_matrix(H), sp.csc_matrix(A), sp.csc_matrix(G)
    diagonal = H.diagonal()
    h_nnz = np.diff(H.indptr) - (diagonal != 0)       # off-diagonal entries per column
    a_nnz, g_nnz = np.diff(A.indptr), np.diff(G.indptr)
    found = []
    for j in np.flatnonzero((x_l == 0.0) & ~np.isfinite(x_u) & (diagonal > 0) & (h_nnz == 0)
                            & (a_nnz == 0) & (g_nnz == 1)):
        row, kappa = G.indices[G.indptr[j]], G.data[G.indptr[j]]
        if kappa > 0 and not np.isfinite(h_u[row]):
            found.append((j, row, kappa, diagonal[j]))
    variable, row, kappa, hessian = (np.array(v) for v in zip(*found)) if found else \
        (np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0), np.zeros(0))
    if len(np.unique(row)) != len(row):
        raise ValueError("dual_active_set: an inequality row has two slacks")
    return SoftRows(variable.astype(np.intp), row.astype(np.intp), kappa, hessian)


@dataclasses.dataclass(frozen=True)
class Solution:
    """What :meth:`DualActiveSet.solve` returns."""

    status: str
    x: np.ndarray | None     # (n,) primal solution (None unless solved)
    y: np.ndarray | None     # (p,) multipliers of A x = b
    z: np.ndarray | None     # (m,) multipliers of the rows of G (CasADi's sign)
    z_x: np.ndarray | None   # (n,) multipliers of the bounds (CasADi's sign)
    iterations: int          # primal-dual steps (each adds, drops or releases one constraint)
    active: int              # constraints active at the solution


class DualActiveSet:
    """The dual active-set method of the module doc, set up once for constant matrices.

    Parameters
    ----------
    H : (n, n) sparse, the Hessian (full, or its upper triangle).
    A : (p, n) sparse, equality rows; G : (m, n) sparse, inequality rows.
    x_l, x_u, h_u : the bounds, for the slack pattern (:func:`soft_rows`); later solves must
        keep the slacks' bounds at ``[0, inf)`` and their rows' upper bounds infinite.
    tol : violation (in the constraints' units) accepted at the solution.
    max_iter : primal-dual steps per solve before it stops with ``ITERATION_LIMIT``.
    """

    def __init__(self, H: sp.spmatrix, A: sp.spmatrix, G: sp.spmatrix, x_l: np.ndarray,
                 x_u: np.ndarray, h_u: np.ndarray, tol: float = 1e-9, max_iter: int = 2000):
        H = sp.csc_matrix(H)
        if sp.tril(H, -1).nnz == 0:
            H = (H + sp.triu(H, 1).T).tocsc()
        A, G = sp.csc_matrix(A), sp.csc_matrix(G)
        self.n, self.p, self.m = H.shape[0], A.shape[0], G.shape[0]
        self.tol, self.max_iter = float(tol), int(max_iter)
        self.soft = soft_rows(H, A, G, x_l, x_u, h_u)
        self.base = np.setdiff1d(np.arange(self.n), self.soft.variable)
        self.n_base = len(self.base)
        self.row_slack = np.full(self.m, -1, dtype=np.intp)     # row -> slack, or -1
        self.row_slack[self.soft.row] = np.arange(len(self.soft.row))
        self.G_base = sp.csr_matrix(G[:, self.base])
        k0 = sp.bmat([[H[self.base][:, self.base], A[:, self.base].T], [A[:, self.base], None]],
                     format="csc")
        singular = ("dual_active_set: the equality-constrained KKT matrix is singular (the "
                    "Hessian must be positive definite on the equalities' null space and the "
                    "equality rows independent)")
        try:
            self._k0 = spl.splu(k0, permc_spec="MMD_AT_PLUS_A")
        except RuntimeError as error:
            raise ValueError(f"{singular}: {error}") from error
        pivots = np.abs(self._k0.U.diagonal())
        if pivots.min(initial=np.inf) <= SINGULAR_PIVOT_RATIO * pivots.max(initial=0.0):
            raise ValueError(f"{singular}: pivot ratio {pivots.min() / pivots.max():.1e}")
        # Constraint ids, each a ">=" row n_a' x >= beta_a:
        #   [0, m) G rows' lower side, [m, 2m) upper side, then x's lower, x's upper bounds
        #   (base variables), then the released slacks' bounds s >= 0.
        self.x_lower_id, self.x_upper_id = 2 * self.m, 2 * self.m + self.n_base
        self.slack_bound_id = 2 * self.m + 2 * self.n_base
        self._normals: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._responses: dict[int, np.ndarray] = {}

    def normal(self, cid: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices and values of constraint ``cid``'s normal over the base variables."""
        found = self._normals.get(cid)
        if found is None:
            if cid < 2 * self.m:
                row, sign = (cid, 1.0) if cid < self.m else (cid - self.m, -1.0)
                lo, hi = self.G_base.indptr[row], self.G_base.indptr[row + 1]
                found = (self.G_base.indices[lo:hi], sign * self.G_base.data[lo:hi])
            elif cid < self.slack_bound_id:
                j, sign = ((cid - self.x_lower_id, 1.0) if cid < self.x_upper_id
                           else (cid - self.x_upper_id, -1.0))
                found = (np.array([j]), np.array([sign]))
            else:
                found = (np.zeros(0, dtype=np.intp), np.zeros(0))
            self._normals[cid] = found
        return found

    def response(self, cid: int) -> np.ndarray:
        """``K0^-1 [n_cid; 0]``: the base variables' and equality multipliers' response to a
        unit force along the normal (cached for the run)."""
        found = self._responses.get(cid)
        if found is None:
            index, value = self.normal(cid)
            rhs = np.zeros(self.n_base + self.p)
            rhs[index] = value
            found = self._k0.solve(rhs) if len(index) else rhs
            self._responses[cid] = found
        return found

    def slack_of(self, cid: int) -> tuple[int, float]:
        """The slack whose value enters constraint ``cid`` and its coefficient, or (-1, 0)."""
        if cid < self.m and self.row_slack[cid] >= 0:
            k = self.row_slack[cid]
            return int(k), float(self.soft.kappa[k])
        if cid >= self.slack_bound_id:
            return cid - self.slack_bound_id, 1.0
        return -1, 0.0

    def unconstrained(self, c: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The equality-constrained minimiser (slacks at zero): base variables, then the
        equality multipliers."""
        return self._k0.solve(np.concatenate([-c[self.base], b]))

    def solve(self, c: np.ndarray, b: np.ndarray, h_l: np.ndarray, h_u: np.ndarray,
              x_l: np.ndarray, x_u: np.ndarray) -> Solution:
        """The QP with these vectors (infinite bounds are absent constraints)."""
        return _Solve(self, c, b, h_l, h_u, x_l, x_u).run()


class _ActiveSet:
    """The active set ``W``: per member its id, multiplier, the slack that enters it (``-1`` if
    none) and that slack's coefficient, its response (a column of ``Y``) and its row and
    column of the Schur complement ``S``. Stored in buffers that grow by doubling; a member
    leaves by swapping the last one into its place (the order carries no meaning)."""

    def __init__(self, rows: int, capacity: int = 16):
        self.size = 0
        self.ids = np.zeros(capacity, dtype=np.intp)
        self.lam = np.zeros(capacity)
        self.slack = np.zeros(capacity, dtype=np.intp)
        self.coef = np.zeros(capacity)
        self._S = np.zeros((capacity, capacity))
        self._Y = np.zeros((rows, capacity), order="F")

    @property
    def S(self) -> np.ndarray:
        return self._S[:self.size, :self.size]

    @property
    def Y(self) -> np.ndarray:
        return self._Y[:, :self.size]

    def __contains__(self, cid: int) -> bool:
        return bool(np.any(self.ids[:self.size] == cid))

    def append(self, cid, lam, slack, coef, schur_column, schur_diagonal, response) -> None:
        k = self.size
        if k == len(self.ids):
            self._grow()
        self.ids[k], self.lam[k], self.slack[k], self.coef[k] = cid, lam, slack, coef
        self._S[k, :k] = self._S[:k, k] = schur_column
        self._S[k, k] = schur_diagonal
        self._Y[:, k] = response
        self.size = k + 1

    def add_to_schur(self, members: np.ndarray, block: np.ndarray) -> None:
        """``S[members, members] += block``."""
        self._S[np.ix_(members, members)] += block

    def remove(self, q: int) -> None:
        last = self.size - 1
        if q != last:
            for array in (self.ids, self.lam, self.slack, self.coef):
                array[q] = array[last]
            self._S[q, :] = self._S[last, :]
            self._S[:, q] = self._S[:, last]
            self._S[q, q] = self._S[last, last]
            self._Y[:, q] = self._Y[:, last]
        self.size = last

    def _grow(self) -> None:
        capacity = 2 * len(self.ids)
        for name in ("ids", "lam", "slack", "coef"):
            old = getattr(self, name)
            setattr(self, name, np.concatenate([old, np.zeros_like(old)]))
        S = np.zeros((capacity, capacity))
        S[:self.size, :self.size] = self.S
        Y = np.zeros((self._Y.shape[0], capacity), order="F")
        Y[:, :self.size] = self.Y
        self._S, self._Y = S, Y


class _Solve:
    """One solve: the vectors, the released slacks and the active set."""

    def __init__(self, qp: DualActiveSet, c, b, h_l, h_u, x_l, x_u):
        soft = qp.soft
        if np.any(x_l[soft.variable] != 0.0) or np.any(np.isfinite(x_u[soft.variable])) \
                or np.any(np.isfinite(h_u[soft.row])):
            raise ValueError("dual_active_set: a slack's bounds or its row's upper bound "
                             "changed since set-up; expected [0, inf) and no upper bound")
        self.qp = qp
        self.c_slack = c[soft.variable]
        self.bounds = np.concatenate([h_l, -h_u, x_l[qp.base], -x_u[qp.base],
                                      np.zeros(len(soft.variable))])   # beta of each id
        self.y0 = qp.unconstrained(c, b)
        self.released = np.zeros(len(soft.variable), dtype=bool)
        self.W = _ActiveSet(qp.n_base + qp.p)
        self.iterations = 0

    # --- the primal point and the constraints at it ------------------------------------------
    def primal(self, extra=None):
        """``(y, s)``: base variables with equality multipliers, and slacks, at the active
        set's multipliers, plus ``extra = (lam, response, slack, coef)`` of one more
        constraint (the one being added)."""
        W, h = self.W, self.qp.soft.hessian
        lam, slack, coef = W.lam[:W.size], W.slack[:W.size], W.coef[:W.size]
        y = self.y0 + W.Y @ lam
        s = np.where(self.released, -self.c_slack / h, 0.0)
        holds = slack >= 0
        holds[holds] = self.released[slack[holds]]
        np.add.at(s, slack[holds], lam[holds] * coef[holds] / h[slack[holds]])
        if extra is not None:
            lam_p, response, k, coef_p = extra
            y += lam_p * response
            if k >= 0 and self.released[k]:
                s[k] += lam_p * coef_p / h[k]
        return y, s

    def values(self, x, s) -> np.ndarray:
        """``n_a' x - beta_a`` of every constraint id (released slacks included)."""
        qp = self.qp
        gx = qp.G_base @ x
        released = np.flatnonzero(self.released)
        gx[qp.soft.row[released]] += qp.soft.kappa[released] * s[released]
        slack_bounds = np.where(self.released, s, np.inf)
        return np.concatenate([gx, -gx, x, -x, slack_bounds]) - self.bounds

    def value(self, cid, x, s) -> float:
        index, coef = self.qp.normal(cid)
        v = coef @ x[index] - self.bounds[cid]
        k, kappa = self.qp.slack_of(cid)
        return v + kappa * s[k] if k >= 0 and self.released[k] else v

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
        qp = self.qp
        while True:
            y, s = self.primal()
            violation = -self.values(y[:qp.n_base], s)
            p = int(np.argmax(violation))                  # the first NaN, if there is one
            if np.isnan(violation[p]):
                return self.failure("non-finite iterate")
            if violation[p] <= qp.tol:
                return self.solution(y, s)
            if p in self.W:
                # Rounding: an active constraint reads as violated; nothing can be added.
                return self.failure(f"active constraint {p} violated by {violation[p]:.2e}")
            status = self.add(p, y, s)
            if status != SOLVED:
                return self.failure(status)

    def add(self, p: int, y, s) -> str:
        """Steps until constraint ``p`` holds (then it joins ``W``), dropping a member whose
        multiplier reaches zero or releasing a slack on the way (Goldfarb and Idnani's inner
        loop)."""
        qp, W, lam_p = self.qp, self.W, 0.0
        p_slack, p_coef = qp.slack_of(p)
        y_p = qp.response(p)
        while True:
            self.iterations += 1
            if self.iterations > qp.max_iter:
                return ITERATION_LIMIT
            s_wp, s_pp = self.schur_column(p)
            r = np.linalg.solve(W.S, s_wp) if W.size else np.zeros(0)    # dual direction
            curvature = s_pp - s_wp @ r                                   # n_p' z
            full = (-self.value(p, y[:qp.n_base], s) / curvature
                    if curvature > 1e-12 * max(s_pp, 1.0) else np.inf)
            drop, blocking = self.drop_step(r)
            release, slack = self.release_step(r, p, lam_p)
            t = min(full, drop, release)
            if not np.isfinite(t):
                return INFEASIBLE
            W.lam[:W.size] -= t * r
            lam_p += t
            if t == full:
                W.append(p, lam_p, p_slack, p_coef, s_wp, s_pp, y_p)
                return SOLVED
            if t == release:
                self.release(slack)
            else:
                W.remove(blocking)
            y, s = self.primal((lam_p, y_p, p_slack, p_coef))

    def drop_step(self, r) -> tuple[float, int]:
        """The step at which an active multiplier reaches zero, and its position in ``W``."""
        positive = np.flatnonzero(r > 1e-12 * max(1.0, np.abs(r).max(initial=0.0)))
        if not len(positive):
            return np.inf, -1
        ratios = self.W.lam[positive] / r[positive]
        q = int(np.argmin(ratios))
        return float(ratios[q]), int(positive[q])

    def release_step(self, r, p, lam_p) -> tuple[float, int]:
        """The step at which a slack's bound multiplier ``c_s - kappa lam`` reaches zero (its
        row's multiplier grows to ``c_s / kappa``), and that slack. Along the step ``W``'s
        multipliers change by ``-r``, the added constraint ``p``'s by ``+1``."""
        qp, W = self.qp, self.W
        k_p, coef_p = qp.slack_of(p) if p < qp.m else (-1, 0.0)
        slack = np.append(np.where(W.ids[:W.size] < qp.m, W.slack[:W.size], -1), k_p)
        rate = np.append(-r, 1.0)
        candidate = np.flatnonzero((slack >= 0) & (rate > 0))
        candidate = candidate[~self.released[slack[candidate]]]
        if not len(candidate):
            return np.inf, -1
        lam = np.append(W.lam[:W.size], lam_p)[candidate]
        coef = np.append(W.coef[:W.size], coef_p)[candidate]
        steps = np.maximum(self.c_slack[slack[candidate]] / coef - lam, 0.0) / rate[candidate]
        q = int(np.argmin(steps))
        return float(steps[q]), int(slack[candidate[q]])

    def release(self, k: int) -> None:
        """Slack ``k`` leaves its bound: the members it enters see it through ``1/h``."""
        self.released[k] = True
        W = self.W
        holds = np.flatnonzero(W.slack[:W.size] == k)
        coef = W.coef[holds]
        W.add_to_schur(holds, np.outer(coef, coef) / self.qp.soft.hessian[k])

    # --- results -----------------------------------------------------------------------------
    def solution(self, y, s) -> Solution:
        qp, W = self.qp, self.W
        z = np.zeros(2 * qp.m + 2 * qp.n_base + len(s))
        z[W.ids[:W.size]] = W.lam[:W.size]
        x = np.zeros(qp.n)
        x[qp.base], x[qp.soft.variable] = y[:qp.n_base], s
        z_x = np.zeros(qp.n)
        z_x[qp.base] = z[qp.x_upper_id: qp.slack_bound_id] - z[qp.x_lower_id: qp.x_upper_id]
        # a slack's bound multiplier: c_s - kappa lam_row while held at zero, else its own
        held = np.where(self.released, z[qp.slack_bound_id:],
                        self.c_slack - qp.soft.kappa * z[qp.soft.row])
        z_x[qp.soft.variable] = -held
        return Solution(SOLVED, x, y[qp.n_base:].copy(), z[qp.m: 2 * qp.m] - z[:qp.m], z_x,
                        self.iterations, W.size)

    def failure(self, status: str) -> Solution:
        return Solution(status, None, None, None, None, self.iterations, self.W.size)
