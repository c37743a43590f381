"""The dual active-set QP solver's linear algebra beyond ``K0``'s factor: the active set
``W`` with its Schur complement ``S`` and ``S``'s inverse kept through each change, and solves
with a factorised active-set KKT matrix (:mod:`mixedplatoon.control.qp_active_set`'s doc)."""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spl

#: Active sets up to this size solve with ``S`` by LU (faster there than keeping its inverse).
SMALL_SCHUR = 40
#: A solve with ``S``'s inverse whose residual exceeds this fraction of its terms recomputes it.
SCHUR_RESIDUAL_RATIO = 1e-11
#: The active set's KKT matrix is factorised densely up to this dimension where at least this
#: fraction of its entries is nonzero.
DENSE_KKT_MAX_DIMENSION = 3000
DENSE_KKT_DENSITY = 0.05


def kkt_matrix(blocks: list[list], sizes: list[int]) -> np.ndarray | sp.csc_matrix:
    """The block matrix of ``blocks`` (sparse blocks or None; block row and column ``i`` of
    size ``sizes[i]``): a dense array where :func:`solve_kkt` factorises it densely (small,
    and at least :data:`DENSE_KKT_DENSITY` nonzero), written block by block (assembling it
    sparse first costs more than the factorisation there), else sparse."""
    dim = sum(sizes)
    nnz = sum(block.nnz for row in blocks for block in row if block is not None)
    if not (dim <= DENSE_KKT_MAX_DIMENSION and nnz >= DENSE_KKT_DENSITY * dim * dim):
        return sp.bmat(blocks, format="csc")
    K = np.zeros((dim, dim))
    offset = np.concatenate([[0], np.cumsum(sizes)])
    for i, row in enumerate(blocks):
        for j, block in enumerate(row):
            if block is not None and block.shape[0] and block.shape[1]:
                K[offset[i]:offset[i + 1], offset[j]:offset[j + 1]] = block.toarray()
    return K


def factor_kkt(kkt: np.ndarray | sp.csc_matrix) -> Callable[[np.ndarray], np.ndarray] | None:
    """A solve with ``kkt`` by LU (a function of the right-hand side, returning None where the
    answer is not finite): dense for a dense array or where the sparse matrix is small and
    dense enough for that to be the faster (:data:`DENSE_KKT_DENSITY`), else sparse; None
    where it is singular."""
    dim = kkt.shape[0]
    dense = isinstance(kkt, np.ndarray)
    if dense or (dim <= DENSE_KKT_MAX_DIMENSION and kkt.nnz >= DENSE_KKT_DENSITY * dim * dim):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", la.LinAlgWarning)
            factor = la.lu_factor(kkt if dense else kkt.toarray(), check_finite=False)
        solve = functools.partial(la.lu_solve, factor, check_finite=False)
    else:
        try:
            solve = spl.splu(kkt, permc_spec="COLAMD").solve
        except RuntimeError:
            return None

    def finite_solve(rhs: np.ndarray) -> np.ndarray | None:
        step = solve(rhs)
        return step if np.all(np.isfinite(step)) else None
    return finite_solve


def solve_kkt(kkt: np.ndarray | sp.csc_matrix, rhs: np.ndarray) -> np.ndarray | None:
    """``kkt^-1 rhs`` by LU (:func:`factor_kkt`); None where it is singular."""
    solve = factor_kkt(kkt)
    return None if solve is None else solve(rhs)


class ActiveSet:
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
