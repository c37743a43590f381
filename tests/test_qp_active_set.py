"""The dual active-set QP solver (mixedplatoon.control.qp_active_set) on small random QPs: the KKT
conditions at its solution, the slacks it keeps out of the factorised matrix, its refusals and
its failures. PIQP, an interior-point solver, is the independent reference."""

from __future__ import annotations

import numpy as np
import piqp
import pytest
import scipy.sparse as sp

from mixedplatoon.control.qp_active_set import (
    INFEASIBLE,
    ITERATION_LIMIT,
    SOLVED,
    DualActiveSet,
    soft_rows,
)


def random_qp(seed: int, n: int = 12, p: int = 3, m: int = 8, slacks: int = 0):
    """A strictly convex QP with equalities, two-sided rows, bounds and, optionally, ``slacks``
    rows ``G_i x + s_i >= h_l`` with slacks ``s_i >= 0`` costing ``l1 s + l2 s^2``: matrices
    and vectors, feasible at a random point ``x_feasible`` (with zero slacks)."""
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(n, n))
    H = L @ L.T / n + np.eye(n)
    A = rng.normal(size=(p, n))
    G = rng.normal(size=(m, n))
    x_feasible = rng.normal(size=n)
    gx = G @ x_feasible
    h_l = gx - rng.uniform(0.0, 1.0, m)
    h_u = gx + rng.uniform(0.0, 1.0, m)
    h_u[:slacks] = np.inf                      # the soft rows have a lower bound only
    h_l[2 * m // 3:] = -np.inf                 # some rows bounded above only
    x_l = x_feasible - rng.uniform(0.1, 1.0, n)
    x_u = x_feasible + rng.uniform(0.1, 1.0, n)
    x_u[::3] = np.inf
    c = rng.normal(0.0, 5.0, n)
    b = A @ x_feasible
    if slacks:
        H = sp.block_diag([H, 2.0 * np.eye(slacks)]).toarray()
        A = np.hstack([A, np.zeros((p, slacks))])
        G = np.hstack([G, np.vstack([np.eye(slacks), np.zeros((m - slacks, slacks))])])
        c = np.concatenate([c, np.full(slacks, 3.0)])
        x_l = np.concatenate([x_l, np.zeros(slacks)])
        x_u = np.concatenate([x_u, np.full(slacks, np.inf)])
    return {"H": H, "A": A, "G": G, "c": c, "b": b, "h_l": h_l, "h_u": h_u, "x_l": x_l,
            "x_u": x_u}


def solve(qp: dict, **options):
    solver = DualActiveSet(sp.csc_matrix(qp["H"]), sp.csc_matrix(qp["A"]),
                           sp.csc_matrix(qp["G"]), qp["x_l"], qp["x_u"], qp["h_u"], **options)
    return solver, solver.solve(qp["c"], qp["b"], qp["h_l"], qp["h_u"], qp["x_l"], qp["x_u"])


def piqp_solution(qp: dict) -> np.ndarray:
    solver = piqp.DenseSolver()
    solver.settings.eps_abs, solver.settings.eps_rel = 1e-11, 1e-12
    solver.setup(qp["H"], qp["c"], qp["A"], qp["b"], qp["G"], qp["h_l"], qp["h_u"], qp["x_l"],
                 qp["x_u"])
    assert solver.solve() == piqp.PIQP_SOLVED
    return solver.result.x


def assert_kkt(qp: dict, sol, tol: float = 1e-8) -> None:
    """Stationarity in CasADi's convention, feasibility, and complementary slackness (a
    multiplier's sign says which bound is active, and that bound holds with equality)."""
    x, H, A, G = sol.x, qp["H"], qp["A"], qp["G"]
    stationarity = H @ x + qp["c"] + A.T @ sol.y + G.T @ sol.z + sol.z_x
    assert np.max(np.abs(stationarity)) < tol * max(1.0, np.max(np.abs(qp["c"])))
    np.testing.assert_allclose(A @ x, qp["b"], atol=tol)
    for value, low, high, lam in ((G @ x, qp["h_l"], qp["h_u"], sol.z),
                                  (x, qp["x_l"], qp["x_u"], sol.z_x)):
        assert np.all(value >= low - tol) and np.all(value <= high + tol)
        assert np.all(np.abs(lam[lam < -tol] * (value - low)[lam < -tol]) < 1e-6)
        assert np.all(np.abs(lam[lam > tol] * (high - value)[lam > tol]) < 1e-6)


@pytest.mark.parametrize("seed", range(6))
def test_the_solution_meets_the_kkt_conditions_and_matches_piqp(seed):
    qp = random_qp(seed)
    _, sol = solve(qp)
    assert sol.status == SOLVED and sol.active > 0
    assert_kkt(qp, sol)
    np.testing.assert_allclose(sol.x, piqp_solution(qp), atol=1e-7)


@pytest.mark.parametrize("seed", range(4))
def test_slacks_are_found_kept_out_and_released_where_a_row_cannot_hold(seed):
    """Three soft rows, one of them pushed beyond what the bounds allow: its slack is released
    (positive), the others stay at zero, and the solution is PIQP's on the same QP."""
    qp = random_qp(seed, slacks=3)
    solver = DualActiveSet(sp.csc_matrix(qp["H"]), sp.csc_matrix(qp["A"]),
                           sp.csc_matrix(qp["G"]), qp["x_l"], qp["x_u"], qp["h_u"])
    n = qp["H"].shape[0]
    np.testing.assert_array_equal(solver.soft.variable, [n - 3, n - 2, n - 1])
    np.testing.assert_array_equal(solver.soft.row, [0, 1, 2])
    assert solver.n_base == n - 3
    qp["h_l"][0] += 50.0                       # out of reach: only the slack can meet it
    sol = solver.solve(qp["c"], qp["b"], qp["h_l"], qp["h_u"], qp["x_l"], qp["x_u"])
    assert sol.status == SOLVED
    assert sol.x[n - 3] > 1.0
    assert_kkt(qp, sol)
    np.testing.assert_allclose(sol.x, piqp_solution(qp), atol=1e-7)


def test_soft_rows_skips_variables_that_are_not_slacks():
    qp = random_qp(0, slacks=3)
    n = qp["H"].shape[0]
    H = qp["H"].copy()
    H[n - 1, 0] = H[0, n - 1] = 0.1            # coupled in the cost
    x_u = qp["x_u"].copy()
    x_u[n - 2] = 5.0                           # bounded above
    found = soft_rows(sp.csc_matrix(H), sp.csc_matrix(qp["A"]), sp.csc_matrix(qp["G"]),
                      qp["x_l"], x_u, qp["h_u"])
    np.testing.assert_array_equal(found.variable, [n - 3])


def test_a_solver_set_up_once_solves_each_new_vector():
    """Responses cached by one solve serve the next with other vectors: each solution is a
    fresh solver's."""
    qp = random_qp(7, slacks=2)
    solver, _ = solve(qp)
    rng = np.random.default_rng(1)
    for _ in range(4):
        qp["c"] = qp["c"] + rng.normal(0.0, 2.0, len(qp["c"]))
        qp["h_l"][:2] += rng.uniform(-0.5, 3.0, 2)
        again = solver.solve(qp["c"], qp["b"], qp["h_l"], qp["h_u"], qp["x_l"], qp["x_u"])
        _, fresh = solve(qp)
        assert again.status == fresh.status == SOLVED
        np.testing.assert_allclose(again.x, fresh.x, atol=1e-10)


def test_inconsistent_hard_constraints_are_reported_infeasible():
    qp = random_qp(2)
    qp["x_l"][0], qp["x_u"][0] = 1.0, 0.5      # 1 <= x_0 <= 0.5
    _, sol = solve(qp)
    assert sol.status == INFEASIBLE and sol.x is None


def test_the_iteration_limit_stops_a_solve():
    qp = random_qp(3)
    _, sol = solve(qp, max_iter=1)
    assert sol.status == ITERATION_LIMIT and sol.x is None


def test_a_singular_equality_system_is_refused():
    qp = random_qp(4)
    A = np.vstack([qp["A"], qp["A"][:1]])       # a repeated equality row
    with pytest.raises(ValueError, match="equality-constrained KKT matrix is singular"):
        DualActiveSet(sp.csc_matrix(qp["H"]), sp.csc_matrix(A), sp.csc_matrix(qp["G"]),
                      qp["x_l"], qp["x_u"], qp["h_u"])


def test_changed_slack_bounds_are_refused():
    qp = random_qp(5, slacks=2)
    solver, _ = solve(qp)
    x_u = qp["x_u"].copy()
    x_u[-1] = 1.0
    with pytest.raises(ValueError, match="slack's bounds or its row's upper bound changed"):
        solver.solve(qp["c"], qp["b"], qp["h_l"], qp["h_u"], qp["x_l"], x_u)


def test_an_active_set_beyond_its_first_buffer_grows():
    """A large linear cost pushes most variables to their bounds: more active constraints than
    the active set's first buffers hold (16), and still the KKT conditions."""
    qp = random_qp(8, n=40, p=4, m=12)
    qp["c"] = 50.0 * qp["c"]
    _, sol = solve(qp)
    assert sol.status == SOLVED and sol.active > 16
    assert_kkt(qp, sol)
    np.testing.assert_allclose(sol.x, piqp_solution(qp), atol=1e-7)


def test_a_non_finite_cost_is_reported_not_called_infeasible():
    qp = random_qp(9)
    qp["c"][2] = np.nan
    _, sol = solve(qp)
    assert sol.status == "non-finite iterate" and sol.x is None


def test_the_schur_inverse_follows_appends_removals_and_releases(monkeypatch):
    """The inverse of S kept by the active set (bordering on append, deletion on removal,
    Sherman-Morrison on a released slack) stays the inverse, member by member (kept at
    every size here: SMALL_SCHUR 0)."""
    from mixedplatoon.control.qp_active_set_schur import ActiveSet as _ActiveSet

    monkeypatch.setattr("mixedplatoon.control.qp_active_set_schur.SMALL_SCHUR", 0)
    rng = np.random.default_rng(0)
    L = rng.normal(size=(30, 30))
    M = L @ L.T + 30 * np.eye(30)                 # the Schur complement of 30 candidates
    W, members = _ActiveSet(rows=2, capacity=4), []

    def check():
        S = M[np.ix_(members, members)]
        np.testing.assert_allclose(W.S, S, atol=1e-12)
        np.testing.assert_allclose(W.S_inv @ S, np.eye(len(members)), atol=1e-9)

    for i in range(30):
        column = M[members, i]
        r = W.S_inv @ column
        W.append(i, 1.0, -1, 0.0, column, M[i, i], np.zeros(2), r, M[i, i] - column @ r, 0.0)
        members.append(i)
        check()
        if i % 4 == 3:                            # a removal in the middle
            q = int(rng.integers(len(members)))
            W.remove(q)
            members[q] = members[-1]
            members.pop()
            check()
    block = np.array([0.7, -0.2])
    positions = np.array([1, 4])
    W.add_to_schur(positions, block, 2.5)
    M[np.ix_(np.array(members)[positions], np.array(members)[positions])] += \
        np.outer(block, block) / 2.5
    check()


@pytest.mark.parametrize("ratio", [0.0, np.inf])
def test_primal_steps_by_a_solve_or_by_the_responses_agree(ratio, monkeypatch):
    """Y v from the cached responses and from one solve with the factor (whichever
    SOLVE_COST_RATIO picks) give the same solutions."""
    qp = random_qp(11, n=30, p=5, m=20, slacks=4)
    expected = solve(qp)[1]
    monkeypatch.setattr("mixedplatoon.control.qp_active_set_refine.SOLVE_COST_RATIO", ratio)
    from mixedplatoon.control.qp_active_set_iterations import Solve as _Solve

    original = _Solve.responses_times
    compared = []

    def both_ways(self, values):
        by_responses = self.W.Y @ values
        result = original(self, values)
        np.testing.assert_allclose(result, by_responses, atol=1e-9 * max(1.0, np.abs(
            by_responses).max()))
        compared.append(len(values))
        return result

    monkeypatch.setattr(_Solve, "responses_times", both_ways)
    _, sol = solve(qp)
    assert compared
    assert sol.status == expected.status == SOLVED
    np.testing.assert_allclose(sol.x, expected.x, atol=1e-9)
    assert_kkt(qp, sol)


def unit_solve(lam, S_diagonal):
    """A stand-in for a solve with an active set of these multipliers and Schur diagonal, for
    the ratio tests alone."""
    import types

    from mixedplatoon.control.qp_active_set_iterations import Solve as _Solve
    from mixedplatoon.control.qp_active_set_schur import ActiveSet as _ActiveSet

    W = _ActiveSet(rows=1, capacity=len(lam))
    for i, (value, diagonal) in enumerate(zip(lam, S_diagonal)):
        W.append(i, value, -1, 0.0, np.zeros(i), diagonal, np.zeros(1), np.zeros(i), diagonal,
                 0.0)
    stand_in = types.SimpleNamespace(W=W)
    stand_in.rising = lambda rate, scale: _Solve.rising(stand_in, rate, scale)
    stand_in.ties = lambda lam_p: _Solve.ties(stand_in, lam_p)
    return stand_in, _Solve


def test_the_ratio_test_breaks_near_ties_by_the_largest_rate():
    """Member 0's ratio (1e-13) is the smallest only by rounding (its multiplier 1e-22 is
    noise, its rate 1e-9): of the near ties (within 1e-12 of the multipliers' scale, 1) the
    member with the larger rate is dropped."""
    stand_in, cls = unit_solve([1e-22, 1e-12, 1.0], [1.0, 1.0, 1.0])
    t, q = cls.drop_step(stand_in, np.array([1e-9, 1.0, 1.0]), 0.0, 0.0)
    assert q == 1 and t == pytest.approx(1e-12)


def test_a_negative_multiplier_gives_a_zero_step_not_a_negative_one():
    stand_in, cls = unit_solve([-1e-3, 1.0], [1.0, 1.0])
    t, q = cls.drop_step(stand_in, np.array([1.0, 0.5]), 0.0, 0.0)
    assert (t, q) == (0.0, 0)


def test_a_rate_below_its_natural_scale_is_no_rate():
    """Rates above RATE_RATIO of ``sqrt(s_pp / S_ii)`` count; 1e-12 of it does not."""
    stand_in, cls = unit_solve([0.0, 0.0], [4.0, 4.0])
    s_pp = 1e6
    scale = 1e-10 * np.sqrt(s_pp)
    rising = cls.rising(stand_in, np.array([1e-12, 1e-6]) * np.sqrt(s_pp / 4.0), scale)
    np.testing.assert_array_equal(rising, [1])
