"""The dual active-set QP solver's check of a claimed infeasibility: the phase-one problem
(the smallest largest violation of the constraints, rows normalised, subject to the equalities
and the slacks' bounds), a linear programme solved by HiGHS."""

from __future__ import annotations

import numpy as np
import scipy.optimize as opt
import scipy.sparse as sp

#: A claimed infeasibility is reported when the phase-one violation exceeds this times ``tol``.
PHASE_ONE_MARGIN = 100.0


def phase_one(qp, bounds: np.ndarray, b: np.ndarray) -> float:
    """The smallest largest violation of the constraints (rows normalised) subject to the
    equalities and the slacks' bounds: a linear programme in ``(x_base, s, e)``, solved by
    HiGHS; ``inf`` when HiGHS finds no solution."""
    k = len(qp.soft.variable)
    slacks = sp.csr_matrix((qp.kappa, (qp.soft.row, np.arange(k))), shape=(qp.m, k))
    rows = sp.vstack([sp.hstack([qp.G_base, slacks]), -sp.hstack([qp.G_base, slacks]),
                      sp.hstack([sp.identity(qp.n_base), sp.csr_matrix((qp.n_base, k))]),
                      -sp.hstack([sp.identity(qp.n_base), sp.csr_matrix((qp.n_base, k))])])
    finite = np.isfinite(bounds[:qp.slack_bound_id])
    if not finite.any():
        return 0.0
    # n_a' (x, s) + e >= beta_a, as -n_a'(x, s) - e <= -beta_a
    a_ub = sp.hstack([-rows.tocsr()[finite], -sp.csr_matrix(np.ones((finite.sum(), 1)))])
    a_eq = sp.hstack([qp.A_base, sp.csr_matrix((qp.p, k + 1))])
    cost = np.zeros(qp.n_base + k + 1)
    cost[-1] = 1.0
    result = opt.linprog(
        cost, A_ub=a_ub.tocsr(), b_ub=-bounds[:qp.slack_bound_id][finite],
        A_eq=a_eq.tocsr() if qp.p else None, b_eq=b if qp.p else None,
        bounds=[(None, None)] * qp.n_base + [(0.0, None)] * (k + 1), method="highs",
        options={"primal_feasibility_tolerance": 1e-10,
                 "dual_feasibility_tolerance": 1e-10})
    return float(result.fun) if result.status == 0 else np.inf
