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
``S = [n_a' y_b]`` is a small dense matrix of ``|W|`` rows, kept with its inverse (updated in
``|W|^2`` per change). So a step costs at most one sparse solve (the primal step, where ``W``
is large enough for that to beat combining the cached responses) plus work in ``|W|^2``, not a
factorisation of the whole KKT system: on the MPC's AV x time grid a sparse factorisation
grows like ``n_av * N^2`` while ``N < n_av``, a solve only like the factor's size.

The method needs ``H`` positive definite on the null space of ``A`` and ``A`` of full row rank
(``K0`` nonsingular); a problem without them is refused at set-up, naming the dependent
equality rows or the variable without curvature where it can.

**Soft rows.** A variable ``s`` that appears in one inequality row only, with coefficient
``kappa > 0``, a lower bound on that row and none above, a diagonal Hessian entry ``h > 0``, no
other Hessian or equality entry, and bounds ``[0, inf)`` is a slack of that row (the MPC's gap
slacks, with the L1 + L2 penalty ``l1 s + l2 s^2``). Slacks are kept out of ``K0``. A slack
with a cost ``c_s >= 0`` starts at its bound ``s = 0``, active with multiplier
``c_s - kappa lam_row >= 0``, and is *released* into the problem when its row's multiplier
reaches ``c_s / kappa``; one with ``c_s < 0`` starts released, at ``s = -c_s / h``, with its
bound ``s >= 0`` an ordinary constraint. A released slack's row and bound see it through the
diagonal ``1/h``. Without this, each of the many slacks would be a constraint to add at every
step.

**Numerics.** Rounding must not decide what the method does, so every test is relative to the
problem's scale:

- Rows are normalised (``G``'s rows, slack coefficient included, to unit 2-norm; bounds have
  unit normals): violations are distances in ``x``, and the multipliers of all constraints are
  comparable. ``tol`` is the distance accepted, raised to :data:`ROUNDING_FLOOR` times
  ``|n_a|' |x| + |beta_a|`` where ``x`` is so large that rounding alone exceeds it.
- The iterate ``x`` is kept and moved by each step (not rebuilt from the multipliers as the
  equality-constrained minimiser plus corrections, which cancels when that minimiser is far
  away), and refined against the active set's KKT system (iterative refinement: residuals of
  stationarity, equalities, slacks and active constraints; a correction from one solve with
  ``K0`` and one with ``S``, or, where ``S`` is too ill-conditioned for that to converge, from
  a factorisation of the active set's KKT matrix) whenever an active constraint has drifted
  off its bound and before a solution is returned, until the residuals are at rounding level.
- A constraint counts as dependent on the active set when its curvature ``n_p' z``
  (computed from the step ``z`` itself, the rate at which the step satisfies it) is at
  rounding level (:data:`NOISE`) of the terms it is computed from, or when ``W`` already has
  as many members as the space has dimensions (rounding cannot tell there); a dependent
  constraint's step moves the multipliers only. The
  iterate's own travel is tracked: where the steps added up to much more than the iterate
  (:data:`TRAVEL_RATIO`), it is refined before it is returned.
- Solves with ``S`` use its kept inverse beyond :data:`SMALL_SCHUR` members (fast, but not
  backward stable where ``S`` is ill-conditioned); once an active constraint has drifted off
  its bound after a step, or an active one reads as violated, every later solve of that run
  is by LU of ``S`` (the inverse's rounding, times a long step, is what moves the iterate off
  the active set).
- ``S`` is formed from the responses ``K0^-1 n_a``, so where ``H`` is ill-conditioned and
  ``W`` nearly spans the space (condition numbers of ``S`` 1e10 and more), its rounding
  decides the step: the multipliers' rates ``r`` and the added constraint's rate come out
  wrong by far more than rounding, the ratio test drops the wrong member and the steps cycle.
  A step is therefore checked where it is computed: the members' rates along it (zero in
  exact arithmetic) beyond :data:`DIRECTION_RATIO` of the added constraint's rate and beyond
  rounding make it be computed again from a factorisation of the active set's KKT matrix
  (backward stable; the factor is kept while ``W`` and the released slacks stay the same).
- A multiplier's rate counts as positive above :data:`RATE_RATIO` of its natural scale
  ``sqrt(n_p'K0^-1 n_p / S_ii)``; the step to a dropped constraint is a two-pass (Harris)
  ratio test: of the members within :data:`MULTIPLIER_RATIO` of the smallest ratio, the one
  with the largest rate is dropped; a member dropped with a multiplier off zero marks the
  iterate for refinement.
- A claimed infeasibility (no step can satisfy the added constraint) is checked with a
  phase-one problem (the smallest largest violation, a linear programme solved by HiGHS)
  before it is reported: ``infeasible`` only when that violation exceeds
  :data:`PHASE_ONE_MARGIN` times ``tol``. Otherwise the step is retried without the
  thresholds, and the solve ends as a numerical failure if it still finds none.
- A solution is returned only when no constraint is violated by more than its tolerance,
  the residuals are at rounding level and no multiplier has the wrong sign (by more than
  :data:`DUAL_RATIO` of the multipliers' scale); a multiplier that rounding left with the
  wrong sign is repaired by dropping its constraint (or releasing its slack) and refining.

Multipliers follow CasADi's convention (``grad f + A' y + G' z + z_x = 0``; a multiplier is
positive where an upper bound is active, negative at a lower bound), for the rows as given.

**Parts.** This module sets the problem up (``K0``'s factor, the normalised rows, the cached
responses: :class:`DualActiveSet`); :mod:`~mixedplatoon.control.qp_active_set_form` holds the
statuses, the answer record, the slack pattern and the set-up's refusals;
:mod:`~mixedplatoon.control.qp_active_set_schur` the active set with ``S`` and its inverse;
:mod:`~mixedplatoon.control.qp_active_set_iterations` one solve's iterations and ratio tests;
:mod:`~mixedplatoon.control.qp_active_set_refine` the residuals and the refinement;
:mod:`~mixedplatoon.control.qp_active_set_phase_one` the check of a claimed infeasibility. The
constants named above live in the part that uses them.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

from mixedplatoon.control.qp_active_set_form import (
    DEFAULT_MIN_ITERATIONS,
    INFEASIBLE,
    ITERATION_LIMIT,
    NON_FINITE,
    NUMERICAL_FAILURE,
    SINGULAR_PIVOT_RATIO,
    SOLVED,
    SoftRows,
    Solution,
    inf_norm,
    row_norms,
    singular_kkt_reason,
    soft_rows,
    symmetric,
)
from mixedplatoon.control.qp_active_set_iterations import Solve

__all__ = [
    "INFEASIBLE",
    "ITERATION_LIMIT",
    "NON_FINITE",
    "NUMERICAL_FAILURE",
    "SOLVED",
    "DualActiveSet",
    "SoftRows",
    "Solution",
    "singular_kkt_reason",
    "soft_rows",
]


class DualActiveSet:
    """The dual active-set method of the module doc, set up once for constant matrices.

    Parameters
    ----------
    H : (n, n) sparse, the Hessian (full and symmetric, or its upper triangle).
    A : (p, n) sparse, equality rows (linearly independent); G : (m, n) sparse, inequality rows.
    x_l, x_u, h_u : the bounds, for the slack pattern (:func:`soft_rows`); later solves must
        keep the slacks' bounds at ``[0, inf)`` and their rows' upper bounds infinite.
    tol : violation accepted at the solution, as a distance in ``x`` (rows normalised; raised
        where rounding alone exceeds it, module doc *Numerics*).
    max_iter : primal-dual steps per solve before it stops with ``ITERATION_LIMIT`` (None:
        ten per variable and inequality row, at least :data:`DEFAULT_MIN_ITERATIONS`).

    Raises
    ------
    ValueError
        When ``H`` is not symmetric, or the equality-constrained KKT matrix is singular (the
        message names dependent equality rows or a variable without curvature where it can).
    """

    def __init__(self, H: sp.spmatrix, A: sp.spmatrix, G: sp.spmatrix, x_l: np.ndarray,
                 x_u: np.ndarray, h_u: np.ndarray, tol: float = 1e-9,
                 max_iter: int | None = None):
        H = symmetric(H)
        A, G = sp.csc_matrix(A), sp.csc_matrix(G)
        self.n, self.p, self.m = H.shape[0], A.shape[0], G.shape[0]
        self.tol = float(tol)
        self.max_iter = (max(DEFAULT_MIN_ITERATIONS, 10 * (self.n + self.m)) if max_iter is None
                         else int(max_iter))
        self.soft = soft_rows(H, A, G, x_l, x_u, h_u)
        self.base = np.setdiff1d(np.arange(self.n), self.soft.variable)
        self.n_base = len(self.base)
        self.row_slack = np.full(self.m, -1, dtype=np.intp)     # row -> slack, or -1
        self.row_slack[self.soft.row] = np.arange(len(self.soft.row))
        self.row_norm = row_norms(G)
        self.G_base = sp.csr_matrix(sp.diags(1.0 / self.row_norm, shape=(self.m, self.m))
                                    @ G[:, self.base])
        self.kappa = self.soft.kappa / self.row_norm[self.soft.row]     # normalised rows
        self.H_base = sp.csr_matrix(H[self.base][:, self.base])
        self.A_base = sp.csr_matrix(A[:, self.base])
        self._k0 = self._factorise()
        self.solve_cost = self._k0.L.nnz + self._k0.U.nnz      # entries a solve reads
        # Constraint ids, each a ">=" row n_a' x >= beta_a (rows normalised):
        #   [0, m) G rows' lower side, [m, 2m) upper side, then x's lower, x's upper bounds
        #   (base variables), then the released slacks' bounds s >= 0.
        self.x_lower_id, self.x_upper_id = 2 * self.m, 2 * self.m + self.n_base
        self.slack_bound_id = 2 * self.m + 2 * self.n_base
        self.n_ids = self.slack_bound_id + len(self.soft.variable)
        self.G_abs = abs(self.G_base)
        self.no_slack_step = np.zeros(len(self.soft.variable))      # read only
        self.G_base_T = sp.csr_matrix(self.G_base.T)
        row_l1 = self.G_abs.sum(axis=1).A1
        row_l1[self.soft.row] += self.kappa
        self.max_l1_norm = max(row_l1.max(initial=0.0), 1.0)     # bounds: 1
        # matrix inf-norms, for the residuals' scale
        self.norm_H = inf_norm(self.H_base)
        self.norm_A, self.norm_At = inf_norm(self.A_base), inf_norm(self.A_base.T)
        self.norm_Gt = inf_norm(self.G_base_T)
        self._normals: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._responses: dict[int, np.ndarray] = {}

    def _factorise(self):
        """The LU factor of ``K0``; a singular ``K0`` is refused with its reason."""
        k0 = sp.bmat([[self.H_base, self.A_base.T], [self.A_base, None]], format="csc")
        factor, problem = None, ""
        try:
            factor = spl.splu(k0, permc_spec="COLAMD")
            pivots = np.abs(factor.U.diagonal())
            if pivots.min(initial=np.inf) <= SINGULAR_PIVOT_RATIO * pivots.max(initial=0.0):
                problem = f"pivot ratio {pivots.min() / pivots.max():.1e}"
        except RuntimeError as error:
            problem = str(error)
        if problem:
            raise ValueError("dual_active_set: the equality-constrained KKT matrix is singular "
                             f"({problem}): "
                             f"{singular_kkt_reason(self.H_base, self.A_base, self.base)}")
        return factor

    def describe(self, cid: int) -> str:
        """Constraint ``cid`` in the QP's terms (row or variable, which side)."""
        if cid < 2 * self.m:
            return f"row {cid % self.m} {'lower' if cid < self.m else 'upper'} bound"
        if cid < self.slack_bound_id:
            j = (cid - self.x_lower_id) % self.n_base
            side = "lower" if cid < self.x_upper_id else "upper"
            return f"variable {self.base[j]} {side} bound"
        return f"slack variable {self.soft.variable[cid - self.slack_bound_id]} bound s >= 0"

    def normal(self, cid: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices and values of constraint ``cid``'s (normalised) normal over the base
        variables."""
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
        """The slack whose value enters constraint ``cid`` and its (normalised) coefficient,
        or (-1, 0)."""
        if cid < self.m and self.row_slack[cid] >= 0:
            k = self.row_slack[cid]
            return int(k), float(self.kappa[k])
        if cid >= self.slack_bound_id:
            return cid - self.slack_bound_id, 1.0
        return -1, 0.0

    def products(self, x: np.ndarray, absolute: bool = False) -> np.ndarray:
        """``n_a' x`` of every constraint id over the base variables (slacks left out); with
        ``absolute``, ``|n_a|' x``."""
        if absolute:
            gx = self.G_abs @ x
            return np.concatenate([gx, gx, x, x, np.zeros(len(self.soft.variable))])
        gx = self.G_base @ x
        return np.concatenate([gx, -gx, x, -x, np.zeros(len(self.soft.variable))])

    def unconstrained(self, c: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The equality-constrained minimiser (slacks at zero): base variables, then the
        equality multipliers."""
        return self._k0.solve(np.concatenate([-c[self.base], b]))

    def solve(self, c: np.ndarray, b: np.ndarray, h_l: np.ndarray, h_u: np.ndarray,
              x_l: np.ndarray, x_u: np.ndarray) -> Solution:
        """The QP with these vectors (infinite bounds are absent constraints)."""
        return Solve(self, c, b, h_l, h_u, x_l, x_u).run()
