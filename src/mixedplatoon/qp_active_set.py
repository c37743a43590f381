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
  the active set). This does not make the hardest random problems (n 150-350 near a vertex,
  condition numbers 1e5-1e7) reliable: whether they solve or cycle to the iteration limit
  depends on rounding (the same problem solved in one process and failed in another).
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
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import scipy.linalg as la
import scipy.optimize as opt
import scipy.sparse as sp
import scipy.sparse.linalg as spl

#: Statuses of :meth:`DualActiveSet.solve` (a numerical failure's status starts with its own).
SOLVED = "solved"
INFEASIBLE = "infeasible"
ITERATION_LIMIT = "iteration limit"
NON_FINITE = "non-finite iterate"
NUMERICAL_FAILURE = "numerical failure"
#: The least default iteration limit (``max_iter=None``).
DEFAULT_MIN_ITERATIONS = 2000
#: A factor's smallest pivot at most this fraction of its largest: the matrix is singular.
SINGULAR_PIVOT_RATIO = 1e-13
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
#: Residuals at most this fraction of their terms' scale (and active constraints within this
#: fraction of their tolerance) need no refinement.
RESIDUAL_RATIO = 1e-12
ACTIVE_RESIDUAL_RATIO = 1e-2
#: Active sets up to this size solve with ``S`` by LU (faster there than keeping its inverse).
SMALL_SCHUR = 40
#: A solve with ``S``'s inverse whose residual exceeds this fraction of its terms recomputes it.
SCHUR_RESIDUAL_RATIO = 1e-11
#: A refinement with ``S`` that left more than this fraction of the residual it started from
#: is followed by one with a factorisation of the active set's KKT matrix.
SCHUR_CONTRACTION = 1e-3
#: ``Y v`` is one solve with ``K0``'s factor, not a product with the cached responses, where
#: ``Y`` has more than this many times the factor's entries (the two cost alike per entry).
SOLVE_COST_RATIO = 1.5
#: The active set's KKT matrix is factorised densely up to this dimension where at least this
#: fraction of its entries is nonzero.
DENSE_KKT_MAX_DIMENSION = 3000
DENSE_KKT_DENSITY = 0.05
#: Refinements in a row (without a constraint added) before an active violation is a failure.
MAX_REFINEMENTS = 5
#: A multiplier of the wrong sign by more than this fraction of the multipliers' scale, at the
#: end, is repaired (:meth:`_Solve.repair`).
DUAL_RATIO = 1e-8
#: Repairs of a wrong-signed multiplier (:meth:`_Solve.repair`) before a solve fails.
MAX_REPAIRS = 10
#: A claimed infeasibility is reported when the phase-one violation exceeds this times ``tol``.
PHASE_ONE_MARGIN = 100.0
#: Equality systems up to this many entries are checked densely for dependent rows when the
#: KKT matrix is singular (the check names them); larger ones get the general message.
RANK_CHECK_MAX_ENTRIES = 4_000_000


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


def _symmetric(H: sp.spmatrix) -> sp.csc_matrix:
    """The full Hessian from its upper triangle or from both; refused when not symmetric."""
    H = sp.csc_matrix(H)
    if sp.tril(H, -1).nnz == 0:
        return (H + sp.triu(H, 1).T).tocsc()
    asymmetry = sp.triu(abs(H - H.T), 1).tocoo()
    limit = 1e-12 * max(abs(H).max(), np.finfo(float).tiny)
    if asymmetry.nnz and asymmetry.data.max() > limit:
        k = int(np.argmax(asymmetry.data))
        i, j = asymmetry.row[k], asymmetry.col[k]
        raise ValueError(f"dual_active_set: the Hessian is not symmetric: H[{i}, {j}] = "
                         f"{H[i, j]:.6g} but H[{j}, {i}] = {H[j, i]:.6g}; give a symmetric "
                         "matrix or its upper triangle")
    return H


def singular_kkt_reason(H: sp.spmatrix, A: sp.spmatrix, variables: np.ndarray) -> str:
    """Why ``[H A'; A 0]`` is singular, naming what it can: dependent rows of ``A`` (a zero
    row, or rows a rank-revealing QR leaves out, for systems up to
    :data:`RANK_CHECK_MAX_ENTRIES` entries), else variables without curvature that no equality
    involves (``variables`` maps columns to the QP's variable numbers)."""
    A = sp.csr_matrix(A)
    zero = np.flatnonzero(np.diff(A.indptr) == 0)
    if len(zero):
        return (f"equality row(s) {zero[:5].tolist()} are zero; expected linearly "
                "independent equality rows")
    p, n = A.shape
    if p and p * n <= RANK_CHECK_MAX_ENTRIES:
        R, order = la.qr(A.T.toarray(), mode="r", pivoting=True)
        magnitude = np.abs(np.diag(R))
        rank = int(np.sum(magnitude > 1e-10 * magnitude.max(initial=0.0)))
        if rank < p:
            dependent = np.sort(order[rank:])
            return (f"equality row(s) {dependent[:5].tolist()} are linear combinations of the "
                    f"others (rank {rank} of {p} rows); expected linearly independent rows")
    H = sp.csc_matrix(H)
    free = np.flatnonzero((abs(H).sum(axis=0).A1 == 0) & (np.diff(sp.csc_matrix(A).indptr)
                                                             == 0))
    if len(free):
        return (f"variable(s) {variables[free[:5]].tolist()} have no Hessian entry and no "
                "equality; expected a Hessian positive definite on the equalities' null space")
    return ("expected a Hessian positive definite on the equalities' null space and linearly "
            "independent equality rows")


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
        H = _symmetric(H)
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
        self.row_norm = _row_norms(G)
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
        self.norm_H = _inf_norm(self.H_base)
        self.norm_A, self.norm_At = _inf_norm(self.A_base), _inf_norm(self.A_base.T)
        self.norm_Gt = _inf_norm(self.G_base_T)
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
        return _Solve(self, c, b, h_l, h_u, x_l, x_u).run()


def _at(values: np.ndarray | float, index: np.ndarray) -> np.ndarray | float:
    """``values[index]``, or the scalar ``values`` itself."""
    return values if isinstance(values, float) else values[index]


def _solve_kkt(kkt: sp.csc_matrix, rhs: np.ndarray) -> np.ndarray | None:
    """``kkt^-1 rhs`` by LU: dense where the matrix is small and dense enough for that to be
    the faster (:data:`DENSE_KKT_DENSITY`), else sparse; None where it is singular."""
    dim = kkt.shape[0]
    if dim <= DENSE_KKT_MAX_DIMENSION and kkt.nnz >= DENSE_KKT_DENSITY * dim * dim:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", la.LinAlgWarning)
            step = la.lu_solve(la.lu_factor(kkt.toarray(), check_finite=False), rhs,
                               check_finite=False)
        return step if np.all(np.isfinite(step)) else None
    try:
        return spl.splu(kkt, permc_spec="COLAMD").solve(rhs)
    except RuntimeError:
        return None


def _row_norms(G: sp.spmatrix) -> np.ndarray:
    """2-norms of ``G``'s rows (1 for a zero row)."""
    norms = np.sqrt(np.asarray(sp.csr_matrix(G).multiply(G).sum(axis=1)).ravel())
    return np.where(norms > 0, norms, 1.0)


def _inf_norm(M: sp.spmatrix) -> float:
    """The largest row sum of ``|M|`` (0 for an empty matrix)."""
    return float(abs(M).sum(axis=1).A1.max()) if M.shape[0] and M.shape[1] else 0.0


class _ActiveSet:
    """The active set ``W``: per member its id, multiplier, the slack that enters it (``-1`` if
    none) and that slack's coefficient, its response (a column of ``Y``) and its row and
    column of the Schur complement ``S``, and ``S``'s inverse, updated with each change
    (bordering, deletion, Sherman-Morrison: work in ``|W|^2``) and recomputed where a solve
    with it leaves a residual above rounding level (:meth:`solve`). Stored in buffers that
    grow by doubling; a member leaves by swapping the last one into its place (the order
    carries no meaning)."""

    def __init__(self, rows: int, capacity: int = 16):
        self.size = 0
        self.ids = np.zeros(capacity, dtype=np.intp)
        self.lam = np.zeros(capacity)
        self.slack = np.zeros(capacity, dtype=np.intp)
        self.coef = np.zeros(capacity)
        self.sizes = np.zeros(capacity)     # each response's largest entry
        self._S = np.zeros((capacity, capacity))
        self._S_inv = np.zeros((capacity, capacity))
        self.inverse_fresh = True       # _S_inv holds S's inverse (kept beyond SMALL_SCHUR)
        self.by_lu = False              # solve with S by LU at every size (set on drift)
        self._Y = np.zeros((rows, capacity), order="F")

    @property
    def S(self) -> np.ndarray:
        return self._S[:self.size, :self.size]

    @property
    def S_inv(self) -> np.ndarray:
        return self._S_inv[:self.size, :self.size]

    @property
    def Y(self) -> np.ndarray:
        return self._Y[:, :self.size]

    @property
    def multipliers(self) -> np.ndarray:
        return self.lam[:self.size]

    def __contains__(self, cid: int) -> bool:
        return bool(np.any(self.ids[:self.size] == cid))

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """``S^-1 rhs``: by LU up to :data:`SMALL_SCHUR` members (or at every size once
        ``by_lu`` is set), else with the inverse and one
        step of refinement, the inverse computed afresh where it is stale or the residual is
        above :data:`SCHUR_RESIDUAL_RATIO` of its terms."""
        k = self.size
        if not k:
            return np.zeros(0)
        S = self.S
        if k <= SMALL_SCHUR or self.by_lu:
            return np.linalg.solve(S, rhs)
        if not self.inverse_fresh:
            self._S_inv[:k, :k] = np.linalg.inv(S)
            self.inverse_fresh = True
        S_inv = self.S_inv
        with np.errstate(over="ignore", invalid="ignore"):    # a spoilt inverse: recomputed
            r = S_inv @ rhs
            r += S_inv @ (rhs - S @ r)
            size = np.abs(S).sum(axis=1).max() * np.abs(r).max() + np.abs(rhs).max()
            accurate = np.abs(rhs - S @ r).max() <= SCHUR_RESIDUAL_RATIO * size
        if not accurate:
            self._S_inv[:k, :k] = np.linalg.inv(S)
            r = np.linalg.solve(S, rhs)
        return r

    def _keeps_inverse(self, size: int) -> bool:
        """Whether to update the inverse for a change to ``size`` members (else it is marked
        stale: small active sets solve with ``S`` itself)."""
        self.inverse_fresh = self.inverse_fresh and size > SMALL_SCHUR and not self.by_lu
        return self.inverse_fresh

    def append(self, cid, lam, slack, coef, schur_column, schur_diagonal, response,
               r: np.ndarray, curvature: float, size: float) -> None:
        """A new member; ``r = S^-1 schur_column`` and ``curvature = schur_diagonal -
        schur_column' r`` update the inverse; ``size`` is the response's largest entry."""
        k = self.size
        if k == len(self.ids):
            self._grow()
        self.ids[k], self.lam[k], self.slack[k], self.coef[k] = cid, lam, slack, coef
        self.sizes[k] = size
        self._S[k, :k] = self._S[:k, k] = schur_column
        self._S[k, k] = schur_diagonal
        if self._keeps_inverse(k + 1):
            S_inv = self._S_inv
            S_inv[:k, :k] += np.outer(r, r / curvature)
            S_inv[k, :k] = S_inv[:k, k] = -r / curvature
            S_inv[k, k] = 1.0 / curvature
        self._Y[:, k] = response
        self.size = k + 1

    def add_to_schur(self, members: np.ndarray, coef: np.ndarray, hessian: float) -> None:
        """``S[members, members] += coef coef' / hessian`` (a slack released)."""
        self._S[np.ix_(members, members)] += np.outer(coef, coef) / hessian
        if self._keeps_inverse(self.size):
            u = np.zeros(self.size)
            u[members] = coef / np.sqrt(hessian)
            v = self.S_inv @ u
            self._S_inv[:self.size, :self.size] -= np.outer(v, v / (1.0 + u @ v))

    def remove(self, q: int) -> None:
        last = self.size - 1
        if self._keeps_inverse(last):
            S_inv = self.S_inv
            column = S_inv[:, q].copy()
            S_inv -= np.outer(column, column / column[q])
        if q != last:
            for array in (self.ids, self.lam, self.slack, self.coef, self.sizes):
                array[q] = array[last]
            for M in (self._S, self._S_inv):
                M[q, :] = M[last, :]
                M[:, q] = M[:, last]
                M[q, q] = M[last, last]
            self._Y[:, q] = self._Y[:, last]
        self.size = last

    def _grow(self) -> None:
        capacity = 2 * len(self.ids)
        for name in ("ids", "lam", "slack", "coef", "sizes"):
            old = getattr(self, name)
            setattr(self, name, np.concatenate([old, np.zeros_like(old)]))
        for name in ("_S", "_S_inv"):
            M = np.zeros((capacity, capacity))
            M[:self.size, :self.size] = getattr(self, name)[:self.size, :self.size]
            setattr(self, name, M)
        Y = np.zeros((self._Y.shape[0], capacity), order="F")
        Y[:, :self.size] = self.Y
        self._Y = Y


@dataclasses.dataclass
class _Direction:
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


@dataclasses.dataclass
class _Residuals:
    """The active set's KKT residuals at the iterate (module doc, *Numerics*)."""

    stationarity: np.ndarray     # (n_base,)  N lam - c - H x - A' y
    equality: np.ndarray         # (p,)       b - A x
    slack: np.ndarray            # (k,)       kappa lam_row + lam_bound - h s - c_s (released)
    active: np.ndarray           # (|W|,)     beta_a - n_a' x - coef s
    size: float                  # the largest residual as a multiple of its threshold


class _Solve:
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
        self.W = _ActiveSet(qp.n_base + qp.p)
        self.iterations = 0
        self.prefer_direct = False      # refine with the KKT matrix's factor first
        self.stale = False              # the iterate is off the active set's KKT point
        self.accurate, self.residual = True, 0.0     # the last refinement's check

    # --- the constraints at the iterate ------------------------------------------------------
    def values(self) -> np.ndarray:
        """``n_a' x - beta_a`` of every constraint id (released slacks included)."""
        qp, s = self.qp, self.s
        v = qp.products(self.y[:qp.n_base])
        v[qp.slack_bound_id:] = np.inf              # the bounds of slacks held at zero
        if self.any_released:
            released = np.flatnonzero(self.released)
            rows = qp.soft.row[released]
            v[rows] += qp.kappa[released] * s[released]
            v[qp.m + rows] -= qp.kappa[released] * s[released]
            v[qp.slack_bound_id + released] = s[released]
        v -= self.bounds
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
                             > ACTIVE_RESIDUAL_RATIO * _at(tolerance, members))
            done = violation[p] <= _at(tolerance, p)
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

    def direction(self, p: int, y_p: np.ndarray, y_p_size: float) -> _Direction:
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
        index, coef = qp.normal(p)
        rate = coef @ x[index] + (coef_p * ds[k_p] if k_p >= 0 else 0.0)
        size = y_p_size + np.abs(r) @ W.sizes[:W.size]
        if self.any_released:
            size += np.abs(ds).max(initial=0.0)
        return _Direction(r, s_wp, s_pp, s_pp - s_wp @ r, z, ds, float(rate), float(size))

    def step(self, p: int, lam_p: float, d: _Direction, y_p_size: float, strict: bool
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
        violation = self.phase_one()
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

    def move(self, t: float, d: _Direction, primal: bool, lam_p: float) -> None:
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

    # --- accuracy ----------------------------------------------------------------------------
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

    def residuals(self) -> _Residuals:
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
                                     * _at(self.tolerances(), W.ids[:W.size]))).max(initial=0.0)]
        return _Residuals(stationarity, equality, slack, active, float(max(ratios)))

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

    def schur_correction(self, res: _Residuals):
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

    def direct_correction(self, res: _Residuals):
        """The correction ``(dy, ds, dlam)`` from a sparse LU of the active set's KKT matrix
        in the base variables, the released slacks, the equality and ``W``'s multipliers."""
        qp, W = self.qp, self.W
        k, released = W.size, np.flatnonzero(self.released)
        N = self.member_normals()                                   # (n_base, k)
        slack_column = {int(s): i for i, s in enumerate(released)}
        members = self.held_released()
        N_s = sp.csr_matrix((W.coef[members],
                             ([slack_column[int(s)] for s in W.slack[members]], members)),
                            shape=(len(released), k))
        D = sp.diags(qp.soft.hessian[released])
        kkt = sp.bmat([[qp.H_base, None, qp.A_base.T, -N],
                       [None, D, None, -N_s],
                       [qp.A_base, None, None, None],
                       [-N.T, -N_s.T, None, None]], format="csc")
        rhs = np.concatenate([res.stationarity, res.slack[released], res.equality, -res.active])
        step = _solve_kkt(kkt, rhs)
        if step is None:                      # singular: keep the Schur complement's answer
            return self.schur_correction(res)
        nb, nr = qp.n_base, len(released)
        dx, ds_r = step[:nb], step[nb:nb + nr]
        dmu, dlam = step[nb + nr:nb + nr + qp.p], step[nb + nr + qp.p:]
        ds = np.zeros(len(self.s))
        ds[released] = ds_r
        return np.concatenate([dx, dmu]), ds, dlam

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

    def phase_one(self) -> float:
        """The smallest largest violation of the constraints (rows normalised) subject to the
        equalities and the slacks' bounds: a linear programme in ``(x_base, s, e)``, solved by
        HiGHS; ``inf`` when HiGHS finds no solution."""
        qp = self.qp
        k = len(qp.soft.variable)
        slacks = sp.csr_matrix((qp.kappa, (qp.soft.row, np.arange(k))), shape=(qp.m, k))
        rows = sp.vstack([sp.hstack([qp.G_base, slacks]), -sp.hstack([qp.G_base, slacks]),
                          sp.hstack([sp.identity(qp.n_base), sp.csr_matrix((qp.n_base, k))]),
                          -sp.hstack([sp.identity(qp.n_base), sp.csr_matrix((qp.n_base, k))])])
        finite = np.isfinite(self.bounds[:qp.slack_bound_id])
        if not finite.any():
            return 0.0
        # n_a' (x, s) + e >= beta_a, as -n_a'(x, s) - e <= -beta_a
        a_ub = sp.hstack([-rows.tocsr()[finite], -sp.csr_matrix(np.ones((finite.sum(), 1)))])
        a_eq = sp.hstack([qp.A_base, sp.csr_matrix((qp.p, k + 1))])
        cost = np.zeros(qp.n_base + k + 1)
        cost[-1] = 1.0
        result = opt.linprog(
            cost, A_ub=a_ub.tocsr(), b_ub=-self.bounds[:qp.slack_bound_id][finite],
            A_eq=a_eq.tocsr() if qp.p else None, b_eq=self.b if qp.p else None,
            bounds=[(None, None)] * qp.n_base + [(0.0, None)] * (k + 1), method="highs",
            options={"primal_feasibility_tolerance": 1e-10,
                     "dual_feasibility_tolerance": 1e-10})
        return float(result.fun) if result.status == 0 else np.inf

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
