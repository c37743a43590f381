"""The dual active-set QP solver's problem form: its statuses and answer record, the slack
pattern (:func:`soft_rows`), and the set-up's refusals (a Hessian that is not symmetric, a
singular equality-constrained KKT matrix, with the reason named). The method and its numerics
are in :mod:`mixedplatoon.control.qp_active_set`'s doc."""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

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


def symmetric(H: sp.spmatrix) -> sp.csc_matrix:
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


def row_norms(G: sp.spmatrix) -> np.ndarray:
    """2-norms of ``G``'s rows (1 for a zero row)."""
    norms = np.sqrt(np.asarray(sp.csr_matrix(G).multiply(G).sum(axis=1)).ravel())
    return np.where(norms > 0, norms, 1.0)


def inf_norm(M: sp.spmatrix) -> float:
    """The largest row sum of ``|M|`` (0 for an empty matrix)."""
    return float(abs(M).sum(axis=1).A1.max()) if M.shape[0] and M.shape[1] else 0.0
