"""Property tests of the dual active-set QP solver (mixedplatoon.control.qp_active_set) against
PIQP.

Families: random strictly convex QPs of the form it accepts (equalities, two-sided rows,
bounds, slack rows ``G_i x + kappa s >= h_l`` with ``s >= 0``), with Hessian condition numbers
up to 1e8, degenerate ones (rows through the optimum with zero multipliers), rows scaled
1e+-4 and slack curvature down to 1e-8; the issue's hand-built cases; infeasible problems; and
the MPC's own problems at random states of the scaling scenario (20 and 50 AVs, N = 30).

Every answer is judged twice: by its own KKT certificate (primal feasibility, stationarity,
multiplier signs that match finite bounds, and the duality gap those give, all relative to
the problem's scale), and against PIQP at 1e-10 tolerances (objective within 1e-8 relative,
or better). A problem reported infeasible must be one PIQP does not solve. The default run
stays within a minute; ``python -m pytest -m soak`` runs the larger families and checks the
failure counts of the issue (no false infeasible, no wrong answer, at most 1 % other failures).
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import piqp
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mixedplatoon.control import qp_active_set, qp_active_set_iterations, qp_active_set_schur
from mixedplatoon.control.mpc import (
    GpTerms,
    Measurement,
    MpcController,
    MpcSettings,
    checked_gp_function,
)
from mixedplatoon.control.qp_active_set import INFEASIBLE, SOLVED, DualActiveSet
from mixedplatoon.core.config import load_config, stage_params
from mixedplatoon.sim.human import ArxGpHuman
from mixedplatoon.sim.simulation import LoopSettings, simulate
from mixedplatoon.studies.bench_mpc import ProblemRecorder
from mixedplatoon.studies.scaling import case_params, cell_scenario
from test_mpc import ARX, synthetic_gp

try:                        # a second reference where it installs (not in the requirements)
    import clarabel
except ImportError:
    clarabel = None

#: Relative accuracy demanded of a solved answer (the issue's "done when").
OBJECTIVE_RTOL = 1e-8
#: Primal feasibility accepted, relative to ``1 + |row| |x|`` (the solver's tol is 1e-9).
FEASIBILITY_RTOL = 1e-8
#: The KKT certificate's stationarity residual accepted, relative to its terms.
STATIONARITY_RTOL = 1e-7

#: Derandomised (the same examples every run, no example database): the default run is a
#: gate; the soak runs draw new problems.
PROPERTY_SETTINGS = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                             suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(autouse=True, scope="module")
def one_blas_thread():
    """One BLAS thread if threadpoolctl is there: on a shared 2-core machine two OpenBLAS
    threads per process make the dense solves many times slower."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


# --- problems ----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Shape:
    """What a random QP looks like (:func:`random_qp`)."""

    n: int                   # variables besides the slacks
    p: int                   # equality rows
    m: int                   # inequality rows
    log_cond: float          # log10 of the Hessian's condition number
    slacks: int              # soft rows (the first ones), each with its own slack variable
    degenerate: bool         # rows through the optimum with zero multipliers
    row_spread: float        # rows scaled by 10^U(-row_spread, row_spread)
    slack_curvature: float   # the slacks' Hessian entry (1e-8: the issue's tiny curvature)


def random_qp(shape: Shape, seed: int) -> dict:
    """A strictly convex QP of ``shape``, feasible at a random point (its slacks at zero, or
    above where a soft row is pushed out of reach)."""
    rng = np.random.default_rng(seed)
    n, p, m, k = shape.n, shape.p, shape.m, shape.slacks
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eigenvalues = 10.0 ** rng.uniform(-shape.log_cond, 0.0, n)
    eigenvalues[0], eigenvalues[-1] = 1.0, 10.0 ** -shape.log_cond
    H = 10.0 ** rng.uniform(-2, 3) * (Q * eigenvalues) @ Q.T
    H = 0.5 * (H + H.T)
    A = rng.normal(size=(p, n))
    G = rng.normal(size=(m, n)) * 10.0 ** rng.uniform(-shape.row_spread, shape.row_spread,
                                                       (m, 1))
    x_f = rng.normal(size=n) * 10.0 ** rng.uniform(-1, 1)
    gx = G @ x_f
    h_l = gx - rng.uniform(0, 1, m) * (rng.random(m) < 0.8)
    h_u = gx + rng.uniform(0, 1, m) * (rng.random(m) < 0.8)
    h_u[rng.random(m) < 0.4] = np.inf
    h_l[rng.random(m) < 0.3] = -np.inf
    x_l, x_u = x_f - rng.uniform(0, 2, n), x_f + rng.uniform(0, 2, n)
    x_l[rng.random(n) < 0.4] = -np.inf
    x_u[rng.random(n) < 0.4] = np.inf
    c = rng.normal(size=n) * np.abs(H).max() * 10.0 ** rng.uniform(-1, 2)
    if shape.degenerate and m:
        through = rng.random(m) < 0.5
        h_l[through] = gx[through]
        h_u[through & (h_u < h_l)] = np.inf
        lam = np.where(rng.random(m) < 0.5, 0.0, rng.uniform(0, 1, m)) * through
        c = -H @ x_f + G.T @ lam + (A.T @ rng.normal(size=p) if p else 0.0)
    qp = {"H": H, "A": A, "G": G, "c": c, "b": A @ x_f, "h_l": h_l, "h_u": h_u, "x_l": x_l,
          "x_u": x_u}
    return with_slacks(qp, k, shape.slack_curvature, rng) if k else qp


def with_slacks(qp: dict, k: int, curvature: float, rng) -> dict:
    """The first ``k`` rows made soft: ``G_i x + kappa_i s_i >= h_l_i`` (pushed up to 3 beyond
    the feasible point), slack cost ``l1 s + curvature/2 s^2``."""
    m = qp["G"].shape[0]
    rows = np.arange(k)
    gx_bound = np.where(np.isfinite(qp["h_l"][rows]), qp["h_l"][rows], 0.0)
    h_l, h_u = qp["h_l"].copy(), qp["h_u"].copy()
    h_l[rows], h_u[rows] = gx_bound + rng.uniform(-1, 3, k), np.inf
    columns = np.zeros((m, k))
    columns[rows, rows] = 10.0 ** rng.uniform(-1, 1, k)
    return {**qp, "H": sp.block_diag([qp["H"], curvature * np.eye(k)]).toarray(),
            "A": np.hstack([qp["A"], np.zeros((qp["A"].shape[0], k))]),
            "G": np.hstack([qp["G"], columns]), "h_l": h_l, "h_u": h_u,
            "c": np.concatenate([qp["c"], 10.0 ** rng.uniform(-2, 3, k)]),
            "x_l": np.concatenate([qp["x_l"], np.zeros(k)]),
            "x_u": np.concatenate([qp["x_u"], np.full(k, np.inf)])}


@st.composite
def shapes(draw, max_n: int = 30, max_log_cond: float = 8.0, slacks: bool = True,
           degenerate: bool | None = None, row_spread: float | None = None) -> Shape:
    n = draw(st.integers(1, max_n))
    m = draw(st.integers(0, 2 * n + 2))
    return Shape(
        n=n, p=draw(st.integers(0, n - 1)) if n > 1 else 0, m=m,
        log_cond=draw(st.floats(0.0, max_log_cond)),
        slacks=draw(st.integers(0, min(m, 6))) if slacks else 0,
        degenerate=draw(st.booleans()) if degenerate is None else degenerate,
        row_spread=draw(st.sampled_from([0.0, 2.0, 4.0])) if row_spread is None else row_spread,
        slack_curvature=draw(st.sampled_from([1e-8, 1e-2, 1.0, 1e2])))


# --- solving and judging -----------------------------------------------------------------------

def das_solve(qp: dict, **options) -> qp_active_set.Solution:
    solver = DualActiveSet(sp.csc_matrix(qp["H"]), sp.csc_matrix(qp["A"]),
                           sp.csc_matrix(qp["G"]), qp["x_l"], qp["x_u"], qp["h_u"], **options)
    return solver.solve(qp["c"], qp["b"], qp["h_l"], qp["h_u"], qp["x_l"], qp["x_u"])


def piqp_solve(qp: dict) -> np.ndarray | None:
    """PIQP's answer at 1e-10 tolerances (cost scaled), or None where it finds none."""
    sparse = sp.issparse(qp["H"])
    solver = piqp.SparseSolver() if sparse else piqp.DenseSolver()
    s = solver.settings
    s.eps_abs = s.eps_rel = s.eps_duality_gap_abs = s.eps_duality_gap_rel = 1e-10
    s.preconditioner_scale_cost, s.max_iter = True, 500
    H = sp.triu(sp.csc_matrix(qp["H"]), format="csc") if sparse else qp["H"]
    solver.setup(H, qp["c"], qp["A"], qp["b"], qp["G"], qp["h_l"], qp["h_u"], qp["x_l"],
                 qp["x_u"])
    return solver.result.x.copy() if solver.solve() == piqp.PIQP_SOLVED else None


def clarabel_solve(qp: dict) -> np.ndarray | None:
    """Clarabel's answer at 1e-10 tolerances, or None where it finds none (or Clarabel, not
    in the requirements, is not installed)."""
    if clarabel is None:
        return None
    n = len(qp["c"])
    G, A = sp.csr_matrix(qp["G"]), sp.csr_matrix(qp["A"])
    eye = sp.identity(n, format="csr")
    rows, rhs = [A], [qp["b"]]                   # zero cone: A x = b
    inequality_rows, inequality_rhs = [], []     # nonnegative cone: M x <= h
    for M, low, high in ((G, qp["h_l"], qp["h_u"]), (eye, qp["x_l"], qp["x_u"])):
        up, lo = np.isfinite(high), np.isfinite(low)
        inequality_rows += [M[up], -M[lo]]
        inequality_rhs += [high[up], -low[lo]]
    rows += inequality_rows
    rhs += inequality_rhs
    m_ineq = sum(r.shape[0] for r in inequality_rows)
    cones = [clarabel.ZeroConeT(A.shape[0])] if A.shape[0] else []
    if m_ineq:
        cones.append(clarabel.NonnegativeConeT(m_ineq))
    settings_ = clarabel.DefaultSettings()
    settings_.verbose = False
    settings_.tol_gap_abs = settings_.tol_gap_rel = settings_.tol_feas = 1e-10
    settings_.tol_ktratio = 1e-8
    solver = clarabel.DefaultSolver(sp.triu(sp.csc_matrix(full_hessian(qp)), format="csc"),
                                    np.asarray(qp["c"], float),
                                    sp.vstack(rows, format="csc"), np.concatenate(rhs), cones,
                                    settings_)
    result = solver.solve()
    return np.array(result.x) if str(result.status) == "Solved" else None


def reference_solutions(qp: dict) -> list[tuple[str, np.ndarray]]:
    """The reference solvers' answers (PIQP, and Clarabel where it is installed), those that
    found one."""
    found = [("PIQP", piqp_solve(qp)), ("Clarabel", clarabel_solve(qp))]
    return [(name, x) for name, x in found if x is not None]


def full_hessian(qp: dict):
    H = qp["H"]
    if sp.issparse(H) and sp.tril(H, -1).nnz == 0:
        return (H + sp.triu(H, 1).T).tocsr()
    return H


def objective(qp: dict, x: np.ndarray) -> tuple[float, float]:
    """The objective at ``x`` and the size of its terms (the scale of 'relative')."""
    quadratic = 0.5 * x @ (full_hessian(qp) @ x)
    linear = qp["c"] @ x
    return float(quadratic + linear), max(abs(quadratic), abs(linear), 1e-300)


def violation(qp: dict, x: np.ndarray) -> float:
    """The largest violation, each relative to ``1 + |row| |x|``."""
    worst = 0.0
    for M, low, high in ((qp["G"], qp["h_l"], qp["h_u"]), (None, qp["x_l"], qp["x_u"]),
                         (qp["A"], qp["b"], qp["b"])):
        value = x if M is None else M @ x
        size = 1.0 + (np.abs(x) if M is None else abs(M) @ np.abs(x))
        if len(value):
            worst = max(worst, float(np.max(np.maximum(low - value, value - high) / size)))
    return worst


def kkt_problems(qp: dict, sol) -> list[str]:
    """What fails in the answer's KKT certificate (empty: it proves optimality to the
    tolerances): feasibility, stationarity, multipliers pointing at finite bounds only, and
    the duality gap those multipliers give."""
    x, H, A, G = sol.x, full_hessian(qp), qp["A"], qp["G"]
    problems = []
    if violation(qp, x) > FEASIBILITY_RTOL:
        problems.append(f"infeasible by {violation(qp, x):.1e}")
    terms = [H @ x, qp["c"], A.T @ sol.y, G.T @ sol.z, sol.z_x]
    residual = np.abs(sum(terms)).max(initial=0.0)
    size = max(np.abs(t).max(initial=0.0) for t in terms)
    if residual > STATIONARITY_RTOL * max(size, 1e-300):
        problems.append(f"stationarity residual {residual:.1e} of {size:.1e}")
    gap, lam_size = 0.0, max(np.abs(sol.z).max(initial=0.0), np.abs(sol.z_x).max(initial=0.0),
                             1e-300)
    for value, low, high, lam in ((G @ x, qp["h_l"], qp["h_u"], sol.z),
                                  (x, qp["x_l"], qp["x_u"], sol.z_x)):
        upper, lower = np.maximum(lam, 0.0), np.maximum(-lam, 0.0)
        wrong = (upper > 0) & ~np.isfinite(high) | (lower > 0) & ~np.isfinite(low)
        if np.any(np.abs(lam[wrong]) > 1e-9 * lam_size):
            problems.append("a multiplier pushes against an absent bound")
        finite_high, finite_low = np.isfinite(high), np.isfinite(low)
        gap += upper[finite_high] @ (high - value)[finite_high]
        gap += lower[finite_low] @ (value - low)[finite_low]
    _, scale = objective(qp, x)
    if abs(gap) > OBJECTIVE_RTOL * scale:
        problems.append(f"duality gap {gap:.1e} of {scale:.1e}")
    return problems


def infeasibility_gain(qp: dict, sol, x: np.ndarray) -> float:
    """How much lower than the optimum the objective at a slightly infeasible ``x`` can be:
    ``sum |multiplier| * violation`` with the answer's multipliers (Lagrangian duality)."""
    gain = np.abs(sol.y) @ np.abs(qp["A"] @ x - qp["b"]) if len(qp["b"]) else 0.0
    for value, low, high, lam in ((qp["G"] @ x, qp["h_l"], qp["h_u"], sol.z),
                                  (x, qp["x_l"], qp["x_u"], sol.z_x)):
        gain += np.abs(lam) @ np.maximum(np.maximum(low - value, value - high), 0.0)
    return float(gain)


def verdict(qp: dict, sol, references: list[tuple[str, np.ndarray]],
            feasible: bool | None = None) -> str:
    """``ok``, ``wrong: ...`` (solved, and its certificate fails or a reference solver does
    better by more than its own infeasibility allows), ``false infeasible`` (a feasible
    problem: a reference solves it, or ``feasible`` says so, as for the random families, which
    are feasible by construction), ``failed: <status>`` (a feasible problem not solved) or
    ``unknown`` (no reference solves it, its feasibility is not known, and it is not called
    infeasible)."""
    if sol.status == SOLVED:
        problems = kkt_problems(qp, sol)
        f, scale = objective(qp, sol.x)
        for name, reference in references:
            if violation(qp, reference) > 1e-9:
                continue
            f_ref, scale_ref = objective(qp, reference)
            allowed = OBJECTIVE_RTOL * max(scale, scale_ref) + infeasibility_gain(qp, sol,
                                                                                 reference)
            if f - f_ref > allowed:
                problems.append(f"objective {f:.12g} above {name}'s {f_ref:.12g}")
        return f"wrong: {'; '.join(problems)}" if problems else "ok"
    if references or feasible:
        return "false infeasible" if sol.status == INFEASIBLE else f"failed: {sol.status}"
    return "ok" if sol.status == INFEASIBLE else "unknown"


def assert_solves(qp: dict, **options) -> qp_active_set.Solution:
    """The problem (feasible by construction, as every caller's) solved, and right."""
    sol = das_solve(qp, **options)
    outcome = verdict(qp, sol, reference_solutions(qp), feasible=True)
    assert outcome == "ok", outcome
    return sol


# --- random families ---------------------------------------------------------------------------

@PROPERTY_SETTINGS
@given(shapes(max_log_cond=3.0, slacks=False, degenerate=False, row_spread=0.0),
       st.integers(0, 2**32 - 1))
def test_random_well_conditioned_qps(shape, seed):
    assert_solves(random_qp(shape, seed))


@PROPERTY_SETTINGS
@given(shapes(), st.integers(0, 2**32 - 1))
def test_random_ill_conditioned_degenerate_and_slack_patterned_qps(shape, seed):
    """Condition numbers up to 1e8, degenerate rows, rows scaled 1e+-4, soft rows."""
    assert_solves(random_qp(shape, seed))


@PROPERTY_SETTINGS
@given(shapes(max_n=12), st.integers(0, 2**32 - 1), st.integers(0, 4))
def test_the_same_solver_solves_a_sequence_of_vectors(shape, seed, changes):
    """Set up once, solved with new costs and bounds: each answer is right (the cached
    responses and the row scaling serve every solve)."""
    qp = random_qp(shape, seed)
    solver = DualActiveSet(sp.csc_matrix(qp["H"]), sp.csc_matrix(qp["A"]),
                           sp.csc_matrix(qp["G"]), qp["x_l"], qp["x_u"], qp["h_u"])
    rng = np.random.default_rng(seed)
    for _ in range(changes + 1):
        sol = solver.solve(qp["c"], qp["b"], qp["h_l"], qp["h_u"], qp["x_l"], qp["x_u"])
        assert verdict(qp, sol, reference_solutions(qp), feasible=True) == "ok"
        qp = {**qp, "c": qp["c"] * rng.uniform(0.5, 2.0) + rng.normal(size=len(qp["c"])),
              "h_l": qp["h_l"] - rng.uniform(0, 0.5, len(qp["h_l"]))}


@PROPERTY_SETTINGS
@given(shapes(max_n=15, slacks=False), st.integers(0, 2**32 - 1))
def test_inconsistent_bounds_are_reported_infeasible(shape, seed):
    """A variable's bounds crossed, or a row's bound beyond what the bounds allow: reported
    infeasible (after the phase-one check), never solved."""
    qp = random_qp(shape, seed)
    j = seed % shape.n
    qp["x_l"], qp["x_u"] = qp["x_l"].copy(), qp["x_u"].copy()
    qp["x_l"][j], qp["x_u"][j] = 1.0, -1.0
    sol = das_solve(qp)
    assert piqp_solve(qp) is None and sol.status == INFEASIBLE


# --- the hand-built cases --------------------------------------------------------------

def flat_qp(curvature: float, seed: int) -> dict:
    """One direction of curvature ``curvature``, every direction bounded by dense rows."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 30))
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eigenvalues = np.ones(n)
    eigenvalues[0] = curvature
    G = rng.normal(size=(n, n))
    gx = G @ rng.normal(size=n)
    return {"H": (Q * eigenvalues) @ Q.T, "A": np.zeros((0, n)), "G": G,
            "c": rng.normal(size=n), "b": np.zeros(0), "h_l": gx - rng.uniform(0, 1, n),
            "h_u": gx + rng.uniform(0, 1, n), "x_l": np.full(n, -np.inf),
            "x_u": np.full(n, np.inf)}


@pytest.mark.parametrize("curvature", [1e-9, 1e-12])
@pytest.mark.parametrize("seed", range(5))
def test_a_flat_direction(curvature, seed):
    assert_solves(flat_qp(curvature, seed))


@pytest.mark.parametrize("seed", [1051, 1088, 1095])
def test_a_flat_direction_whose_steps_travel_far(seed):
    """Curvature 1e-12: the unconstrained point is 1e12 away and the steps back cancel
    without moving any active row off its bound; only the check of the distance travelled
    sends the answer to refinement (without it these came back solved with stationarity
    residuals of 1e-5 relative)."""
    assert_solves(flat_qp(1e-12, seed))


@pytest.mark.parametrize("seed", range(5))
def test_rows_scaled_by_1e4_and_1e_minus_4(seed):
    rng = np.random.default_rng(seed)
    qp = random_qp(Shape(int(rng.integers(2, 40)), 1, 30, 1.0, 0, False, 0.0, 1.0), seed)
    scale = 10.0 ** rng.choice([-4.0, 4.0], len(qp["h_l"]))
    qp.update(G=qp["G"] * scale[:, None], h_l=qp["h_l"] * scale, h_u=qp["h_u"] * scale)
    sol = assert_solves(qp)
    assert sol.active > 0


@pytest.mark.parametrize("a", [1e-5, 1e-4, 1e-3])
def test_a_stiff_cost_and_a_tiny_row(a):
    """``min 1e5/2 x^2 s.t. a x >= a``: x = 1 (an absolute test on n'K^-1 n called this
    infeasible)."""
    qp = {"H": np.array([[1e5]]), "A": np.zeros((0, 1)), "G": np.array([[a]]), "c": np.zeros(1),
          "b": np.zeros(0), "h_l": np.array([a]), "h_u": np.array([np.inf]),
          "x_l": np.array([-np.inf]), "x_u": np.array([np.inf])}
    sol = assert_solves(qp)
    np.testing.assert_allclose(sol.x, [1.0], rtol=1e-12)


def test_a_tiny_row_bounds_the_distance_it_says():
    """``1e-12 x <= 1e-12`` is ``x <= 1``: its violation counts as a distance in ``x`` (rows
    normalised), not in the row's own units, where 1e-4 would read as 1e-16."""
    qp = {"H": np.eye(1), "A": np.zeros((0, 1)), "G": np.array([[1e-12]]), "c": np.array([-1.0001]),
          "b": np.zeros(0), "h_l": np.array([-np.inf]), "h_u": np.array([1e-12]),
          "x_l": np.array([-np.inf]), "x_u": np.array([np.inf])}
    sol = das_solve(qp)
    assert sol.status == SOLVED
    np.testing.assert_allclose(sol.x, [1.0], atol=1e-9)


def test_a_problem_far_from_the_origin():
    """Variables near 1e9: rounding in ``n'x`` (1e-7 and more) exceeds tol = 1e-9, so an
    absolute tolerance would read the active rows as violated; the floor relative to
    ``|n|'|x|`` does not."""
    rng = np.random.default_rng(2)
    n = 12
    G = rng.normal(size=(8, n))
    centre = np.full(n, 1e9)
    qp = {"H": np.eye(n), "A": np.zeros((0, n)), "G": G, "c": -(centre + rng.normal(size=n)),
          "b": np.zeros(0), "h_l": np.full(8, -np.inf), "h_u": G @ centre,
          "x_l": np.full(n, -np.inf), "x_u": np.full(n, np.inf)}
    sol = assert_solves(qp)
    assert sol.active > 0


#: Condition number 1e8 problems whose steps drift off the active rows (found by solving with
#: the drift check disabled: each then ends without a step, 'no step satisfies ...').
DRIFTING = [(Shape(38, 3, 75, 8.0, 0, False, 0.0, 1.0), 669652944),
            (Shape(17, 2, 30, 8.0, 0, True, 0.0, 1.0), 1794371229),
            (Shape(36, 1, 73, 8.0, 0, True, 0.0, 1.0), 522301232),
            (Shape(14, 3, 25, 8.0, 0, False, 0.0, 1.0), 276323619)]

#: Condition number 1e8 problems that reach a vertex: a further constraint there depends on
#: the active ones, whatever its computed curvature (found by solving without the rule that
#: says so: each then ends with an active row read as violated).
AT_A_VERTEX = [(Shape(26, 3, 53, 8.0, 0, False, 0.0, 1.0), 957498275),
               (Shape(21, 1, 39, 8.0, 0, False, 0.0, 1.0), 1970482841),
               (Shape(37, 2, 44, 8.0, 0, False, 0.0, 1.0), 476666074),
               (Shape(22, 4, 24, 8.0, 0, False, 0.0, 1.0), 597933003)]


@pytest.mark.parametrize("shape, seed", DRIFTING + AT_A_VERTEX)
def test_ill_conditioned_problems_that_drift_or_reach_a_vertex(shape, seed):
    assert_solves(random_qp(shape, seed))


@pytest.mark.parametrize("seed", range(5))
def test_a_tiny_slack_curvature(seed):
    shape = Shape(int(np.random.default_rng(seed).integers(2, 30)), 1, 20, 2.0, 10, False, 0.0,
                  1e-8)
    sol = assert_solves(random_qp(shape, seed))
    assert sol.active > 0


def test_a_slack_with_a_negative_cost_is_not_left_at_its_bound():
    """``min x^2/2 + s^2/2 - s  s.t. x + s >= -10, s >= 0``: s = 1 (it was returned at 0)."""
    qp = {"H": np.eye(2), "A": np.zeros((0, 2)), "G": np.array([[1.0, 1.0]]),
          "c": np.array([0.0, -1.0]), "b": np.zeros(0), "h_l": np.array([-10.0]),
          "h_u": np.array([np.inf]), "x_l": np.array([-np.inf, 0.0]),
          "x_u": np.array([np.inf, np.inf])}
    solver = DualActiveSet(sp.csc_matrix(qp["H"]), sp.csc_matrix(qp["A"]),
                           sp.csc_matrix(qp["G"]), qp["x_l"], qp["x_u"], qp["h_u"])
    assert list(solver.soft.variable) == [1]           # it is detected as a slack
    sol = assert_solves(qp)
    np.testing.assert_allclose(sol.x, [0.0, 1.0], atol=1e-12)


@PROPERTY_SETTINGS
@given(shapes(max_n=15), st.integers(0, 2**32 - 1))
def test_slacks_with_negative_costs(shape, seed):
    """Every slack's cost made negative or zero, so some grow for their own sake."""
    qp = random_qp(dataclasses.replace(shape, slacks=max(shape.slacks, min(shape.m, 1))), seed)
    k = min(max(shape.slacks, min(shape.m, 1)), shape.m)
    if k:
        qp["c"] = qp["c"].copy()
        qp["c"][-k:] = -np.abs(qp["c"][-k:]) * (np.arange(k) % 3 > 0)
    assert_solves(qp)


# --- refusals and guards -----------------------------------------------------------------------

def small_qp(seed: int = 0) -> dict:
    return random_qp(Shape(8, 3, 6, 1.0, 0, False, 0.0, 1.0), seed)


def test_dependent_equality_rows_are_refused_by_name():
    qp = small_qp()
    A = np.vstack([qp["A"], qp["A"][0] + 2.0 * qp["A"][2]])
    with pytest.raises(ValueError, match=r"equality row\(s\) \[\d\] are linear combinations "
                                         r"of the others \(rank 3 of 4 rows\)"):
        DualActiveSet(sp.csc_matrix(qp["H"]), sp.csc_matrix(A), sp.csc_matrix(qp["G"]),
                      qp["x_l"], qp["x_u"], qp["h_u"])


def test_a_zero_equality_row_is_refused_by_name():
    qp = small_qp()
    A = np.vstack([qp["A"][:1], np.zeros((1, 8)), qp["A"][1:]])
    with pytest.raises(ValueError, match=r"equality row\(s\) \[1\] are zero"):
        DualActiveSet(sp.csc_matrix(qp["H"]), sp.csc_matrix(A), sp.csc_matrix(qp["G"]),
                      qp["x_l"], qp["x_u"], qp["h_u"])


def test_a_variable_without_curvature_is_refused_by_name():
    qp = small_qp()
    H = qp["H"].copy()
    H[5, :] = H[:, 5] = 0.0
    A = qp["A"].copy()
    A[:, 5] = 0.0
    with pytest.raises(ValueError, match=r"variable\(s\) \[5\] have no Hessian entry"):
        DualActiveSet(sp.csc_matrix(H), sp.csc_matrix(A), sp.csc_matrix(qp["G"]), qp["x_l"],
                      qp["x_u"], qp["h_u"])


def test_an_asymmetric_hessian_is_refused_by_name():
    qp = small_qp()
    H = qp["H"].copy()
    H[2, 4] += 1.0
    with pytest.raises(ValueError, match=r"not symmetric: H\[2, 4\]"):
        DualActiveSet(sp.csc_matrix(H), sp.csc_matrix(qp["A"]), sp.csc_matrix(qp["G"]),
                      qp["x_l"], qp["x_u"], qp["h_u"])


@pytest.mark.parametrize("equalities", [0, 1])
def test_a_degenerate_vertex_with_more_active_rows_than_dimensions(equalities):
    """Five rows through the optimum of a 3-variable problem (one more with an equality):
    the rows beyond the space's dimensions depend on the others and must not join the
    active set (their multipliers stay with the independent ones)."""
    rng = np.random.default_rng(equalities)
    n, vertex = 3, np.array([1.0, -2.0, 0.5])
    G = rng.normal(size=(5, n))
    A = rng.normal(size=(equalities, n))
    qp = {"H": np.diag([1.0, 2.0, 3.0]), "A": A, "b": A @ vertex, "G": G, "h_l": G @ vertex,
          "h_u": np.full(5, np.inf), "x_l": np.full(n, -np.inf), "x_u": np.full(n, np.inf),
          "c": G.T @ np.ones(5) - np.diag([1.0, 2.0, 3.0]) @ vertex}     # multipliers 1
    sol = assert_solves(qp)
    assert sol.active <= n - equalities
    np.testing.assert_allclose(sol.x, vertex, atol=1e-9)


def test_a_singular_schur_complement_is_a_failure_not_an_exception(monkeypatch):
    def singular(self, rhs):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(qp_active_set_schur.ActiveSet, "solve", singular)
    sol = das_solve(small_qp(1))
    assert sol.status.startswith("numerical failure: Singular matrix") and sol.x is None


def test_an_indefinite_hessian_is_a_failure_naming_the_constraint():
    """``H = diag(1, -1)`` with a nonsingular KKT matrix: the constraint along the negative
    curvature is named, nothing is returned as solved."""
    qp = {"H": np.diag([1.0, -1.0]), "A": np.zeros((0, 2)), "b": np.zeros(0),
          "G": np.array([[0.0, 1.0]]), "h_l": np.array([1.0]), "h_u": np.array([np.inf]),
          "x_l": np.full(2, -np.inf), "x_u": np.full(2, np.inf), "c": np.zeros(2)}
    sol = das_solve(qp)
    assert sol.status == ("numerical failure: negative curvature along row 0 lower bound (the "
                          "Hessian is not positive definite on the equalities' null space)")


def test_a_claimed_infeasibility_is_checked_by_phase_one(monkeypatch):
    """The thresholded step rule made to find no step at all: on a feasible problem the
    phase-one check refutes the claim and the step without thresholds solves it; on an
    infeasible one the claim stands."""
    original = qp_active_set_iterations.Solve.step

    def no_step_with_thresholds(self, p, lam_p, d, y_p_size, strict):
        if strict:
            return np.inf, "", -1, False
        return original(self, p, lam_p, d, y_p_size, strict)

    monkeypatch.setattr(qp_active_set_iterations.Solve, "step", no_step_with_thresholds)
    qp = small_qp(3)
    assert_solves(qp)
    qp["x_l"], qp["x_u"] = qp["x_l"].copy(), qp["x_u"].copy()
    qp["x_l"][0], qp["x_u"][0] = 1.0, -1.0
    assert das_solve(qp).status == INFEASIBLE


def test_a_drifted_iterate_is_refined(monkeypatch):
    """Every step spoilt by a relative 1e-6 (as cancellation does): refinement on the active
    set's KKT system still returns the solution, to the certificate's tolerances."""
    original = qp_active_set_iterations.Solve.move

    def noisy_move(self, t, d, primal, lam_p):
        original(self, t, d, primal, lam_p)
        self.y *= 1.0 + 1e-6 * np.random.default_rng(len(self.y)).standard_normal(len(self.y))

    monkeypatch.setattr(qp_active_set_iterations.Solve, "move", noisy_move)
    for seed in range(3):
        assert_solves(random_qp(Shape(20, 4, 30, 3.0, 3, False, 0.0, 1.0), seed))


def test_after_a_drift_the_schur_complement_is_solved_by_lu(monkeypatch):
    """Beyond SMALL_SCHUR members (here 0) solves use S's kept inverse until a step leaves an
    active constraint off its bound (every step spoilt as in the test above); from then on
    they are by LU, and the answer is still right."""
    monkeypatch.setattr(qp_active_set_schur, "SMALL_SCHUR", 0)
    Solve = qp_active_set_iterations.Solve
    original_move, original_solution = Solve.move, Solve.solution
    by_lu, drifting = [], [False]

    def move(self, t, d, primal, lam_p):
        original_move(self, t, d, primal, lam_p)
        if drifting[0]:
            self.y *= 1.0 + 1e-6 * np.random.default_rng(len(self.y)).standard_normal(
                len(self.y))

    monkeypatch.setattr(qp_active_set_iterations.Solve, "move", move)
    monkeypatch.setattr(qp_active_set_iterations.Solve, "solution",
                        lambda self, z: (by_lu.append(self.W.by_lu), original_solution(self, z))[1])
    qp = random_qp(Shape(20, 4, 30, 3.0, 3, False, 0.0, 1.0), 0)
    assert_solves(qp)
    drifting[0] = True
    assert_solves(qp)
    assert by_lu == [False, True]


def other_side(qp: DualActiveSet, cid: int) -> int:
    """The constraint id of the other bound of ``cid``'s row or variable."""
    if cid < 2 * qp.m:
        return cid + qp.m if cid < qp.m else cid - qp.m
    return cid + qp.n_base if cid < qp.x_upper_id else cid - qp.n_base


def test_a_wrong_signed_multiplier_is_repaired(monkeypatch):
    """A constraint that does not belong to the active set kept in it (here one that holds
    strictly, put in at the first final check of each solve, as rounding can leave one):
    refined to the active set's KKT point its multiplier has the wrong sign; the check drops
    it, refines, and goes on to the solution."""
    original = qp_active_set_iterations.Solve.traveled_far
    spoilt, repaired = set(), []

    def spoil_once(self):
        if id(self) in spoilt or self.W.size + self.qp.p + 1 >= self.qp.n_base:
            return original(self)
        spoilt.add(id(self))
        values = self.values()
        inactive = [q for q in np.argsort(values) if np.isfinite(values[q])
                    and values[q] > 1e-3 and q < self.qp.slack_bound_id and q not in self.W
                    and other_side(self.qp, q) not in self.W]
        self.add(int(inactive[0]))                # joins W at multiplier zero
        return True

    original_repair = qp_active_set_iterations.Solve.repair
    monkeypatch.setattr(qp_active_set_iterations.Solve, "traveled_far", spoil_once)
    monkeypatch.setattr(qp_active_set_iterations.Solve, "repair",
                        lambda self, *a: (repaired.append(a), original_repair(self, *a)))
    for seed in range(8):
        spoilt.clear()
        assert_solves(random_qp(Shape(20, 2, 6, 2.0, 0, False, 0.0, 1.0), seed))
    assert len(repaired) >= 3



def test_a_multiplier_a_refinement_leaves_wrong_signed_is_repaired_before_the_next_step(
        monkeypatch):
    """Mid-run (a violated constraint left to add), a strictly holding constraint put in the
    active set and the iterate marked for refinement: refined, its multiplier has the wrong
    sign, and it is repaired (dropped, refined again) before the next step, not dropped by
    the step without its force (issue 22's random n 150-310 failures: the steps dropped one
    member after another at zero length and the iterate lost the objective it had gained)."""
    Solve = qp_active_set_iterations.Solve
    original_add, original_repair = Solve.add, Solve.repair
    spoilt, mid_run = set(), []

    def spoil_then_add(self, p):
        if id(self) in spoilt or self.W.size < 2 or self.W.size + self.qp.p + 2 >= self.qp.n_base:
            return original_add(self, p)
        spoilt.add(id(self))
        values = self.values()
        inactive = [q for q in np.argsort(values) if np.isfinite(values[q])
                    and values[q] > 1e-3 and q < self.qp.slack_bound_id and q not in self.W
                    and other_side(self.qp, q) not in self.W]
        original_add(self, int(inactive[0]))     # joins W at multiplier zero
        self.stale = True
        return SOLVED                            # back to the loop, p still violated

    def repair(self, kind, which):
        violation = -self.values()
        tolerance = self.tolerances()
        mid_run.append(bool(np.any(violation > tolerance)))
        return original_repair(self, kind, which)

    monkeypatch.setattr(Solve, "add", spoil_then_add)
    monkeypatch.setattr(Solve, "repair", repair)
    for seed in range(8):
        assert_solves(random_qp(Shape(20, 2, 12, 2.0, 0, False, 0.0, 1.0), seed))
    assert len(spoilt) >= 4 and sum(mid_run) >= 4, (len(spoilt), mid_run)



def test_a_repair_that_recurs_mid_run_fails_the_solve_as_cycling(monkeypatch):
    """A member whose multiplier reads wrong-signed after every refinement and that every
    repair puts back (here: the repair drops nothing): the fourth repair of the same
    constraint ends the solve as a numerical failure naming the cycle, not a run to the
    iteration limit."""
    Solve = qp_active_set_iterations.Solve
    original_add = Solve.add
    refined = [0]

    def add_and_mark(self, p):
        status = original_add(self, p)
        self.stale = True                     # every step is followed by a refinement
        return status

    def refine(self):                         # a correction, then converged, in turn
        refined[0] += 1
        return refined[0] % 2 == 1

    def wrong_sign(self):
        z = np.zeros(self.qp.n_ids)
        return (("member", 0) if self.W.size else None), -1.0, z

    monkeypatch.setattr(Solve, "add", add_and_mark)
    monkeypatch.setattr(Solve, "refine", refine)
    monkeypatch.setattr(Solve, "wrong_sign", wrong_sign)
    monkeypatch.setattr(Solve, "repair", lambda self, kind, which: setattr(self, "stale", True))
    sol = das_solve(random_qp(Shape(20, 2, 30, 2.0, 0, False, 0.0, 1.0), 0), max_iter=500)
    assert sol.status.startswith("numerical failure") and "the steps cycle" in sol.status, \
        sol.status


def test_residuals_refinement_cannot_reduce_fail_the_solve(monkeypatch):
    """The equality multipliers spoilt at the end and no correction possible: the residual
    check before returning finds stationarity off and the solve ends as a numerical failure,
    not as the spoilt point solved."""
    spoilt = set()

    def spoil_and_check(self):
        if id(self) not in spoilt:
            spoilt.add(id(self))
            self.y[self.qp.n_base:] += 1.0
        return True

    def no_correction(self, res):
        return np.zeros_like(self.y), np.zeros_like(self.s), np.zeros(self.W.size)

    monkeypatch.setattr(qp_active_set_iterations.Solve, "traveled_far", spoil_and_check)
    monkeypatch.setattr(qp_active_set_iterations.Solve, "schur_correction", no_correction)
    monkeypatch.setattr(qp_active_set_iterations.Solve, "direct_correction", no_correction)
    sol = das_solve(random_qp(Shape(20, 4, 30, 3.0, 3, False, 0.0, 1.0), 0))
    assert sol.status.startswith("numerical failure: KKT residuals") and sol.x is None


def test_a_correction_is_checked_before_the_answer_is_returned(monkeypatch):
    """The equality multipliers spoilt at the end, and refinement that only halves the
    residual each time: after a correction the iterate is checked again before anything is
    returned, so the answer is either right or a failure, never a spoilt point called
    solved."""
    spoilt = set()
    original_far = qp_active_set_iterations.Solve.traveled_far
    original_schur = qp_active_set_iterations.Solve.schur_correction

    def spoil_once(self):
        if id(self) in spoilt:
            return original_far(self)
        spoilt.add(id(self))
        self.y[self.qp.n_base:] += 1.0
        return True

    def half(self, res):
        return tuple(0.5 * part for part in original_schur(self, res))

    def none(self, res):
        return np.zeros_like(self.y), np.zeros_like(self.s), np.zeros(self.W.size)

    monkeypatch.setattr(qp_active_set_iterations.Solve, "traveled_far", spoil_once)
    monkeypatch.setattr(qp_active_set_iterations.Solve, "schur_correction", half)
    monkeypatch.setattr(qp_active_set_iterations.Solve, "direct_correction", none)
    for seed in range(3):
        spoilt.clear()
        qp = random_qp(Shape(20, 4, 30, 3.0, 3, False, 0.0, 1.0), seed)
        outcome = verdict(qp, das_solve(qp), reference_solutions(qp), feasible=True)
        assert not outcome.startswith("wrong"), outcome


def test_a_correction_that_does_not_help_is_undone(monkeypatch):
    """At a solution, the iterate moved off it by 1e-6, the factorised KKT matrix's
    correction made garbage and tried first: refinement undoes it, takes the Schur
    complement's instead, and the residual falls."""
    finished = []
    original = qp_active_set_iterations.Solve.solution
    monkeypatch.setattr(qp_active_set_iterations.Solve, "solution",
                        lambda self, z: (finished.append(self), original(self, z))[1])
    assert das_solve(random_qp(Shape(20, 4, 30, 3.0, 3, False, 0.0, 1.0), 0)).status == SOLVED
    solve = finished[0]
    solve.y *= 1.0 + 1e-6 * np.random.default_rng(0).standard_normal(len(solve.y))
    before = solve.residuals().size

    def garbage(self, res):
        rng = np.random.default_rng(0)
        return (rng.normal(size=self.y.shape), np.zeros_like(self.s),
                rng.normal(size=self.W.size))

    monkeypatch.setattr(qp_active_set_iterations.Solve, "direct_correction", garbage)
    solve.prefer_direct = True
    assert before > 1.0 and solve.refine()
    assert solve.residuals().size < 1e-3 * before


# --- the MPC's problems ------------------------------------------------------------------------

#: Scaling-scenario cells of the MPC family (AVs, horizon), random states per cell.
MPC_CELLS = ((20, 30), (50, 30))
MPC_STATES = 4


@pytest.fixture(scope="module")
def mpc_cells():
    """Per cell: the GP-MPC (sparse QP, dual active-set method, the configured options; the
    synthetic GPs of test_mpc) and the steps of a short closed loop of the scaling scenario
    (:func:`mixedplatoon.studies.bench_mpc.record_problems`' recording, 1.5 s)."""
    params = stage_params(load_config(), "consistent", "control")
    exact, sparse = synthetic_gp("exact", n=150, seed=1), synthetic_gp("sparse", n=150, seed=1)
    cells = {}
    for n_av, horizon in MPC_CELLS:
        p = {**case_params(params, params["scaling"], horizon,
                           {"formulation": "sparse", "solver": "dual_active_set"}),
             "jit_plan_function": False}
        settings_ = MpcSettings.from_params(p)
        loop = LoopSettings.from_params(p)
        arx = loop.loop_arx(ARX)
        controller = MpcController(settings_, arx, n_av, checked_gp_function(sparse, settings_))
        recorder = ProblemRecorder()
        scenario = cell_scenario({**params["scaling"]["scenario"], "duration_s": 1.5}, n_av)
        simulate(scenario, controller, ArxGpHuman(arx, exact, loop.plant_v_hv_min_mps), loop,
                 recorders=(recorder,))
        # step 0's problem twice: the warm-up solve's (the same problem), as the states drawn
        # from these steps were drawn when the recording held the warm-up too
        cells[(n_av, horizon)] = (controller, [recorder.steps[0], *recorder.steps])
    return cells


def random_state(recorded, rng, horizon: int, spread: float) -> tuple[Measurement, GpTerms]:
    """A state near a recorded one: gaps, velocities and histories moved by up to ``spread``
    (m, m/s), a new reference and new GP terms."""
    meas = recorded.meas
    M = len(meas.p_av_m)
    gaps = np.maximum(-np.diff(meas.p_av_m) + spread * rng.uniform(-2, 2, M - 1), 12.0)
    p_av = meas.p_av_m[0] - np.concatenate([[0.0], np.cumsum(gaps)])
    v_av = np.clip(meas.v_av_mps + spread * rng.normal(0, 1, M), 0.0, 33.0)
    hv_gap = max(meas.p_av_m[-1] - meas.p_hv_m + spread * rng.uniform(-2, 2), 12.0)
    state = Measurement(
        p_av, v_av, float(p_av[-1] - hv_gap), float(np.clip(meas.v_hv_mps + spread *
                                                            rng.normal(), 0.0, 33.0)),
        np.clip(meas.v_hv_hist_mps + spread * rng.normal(0, 0.3, 4), 0.0, 35.0),
        np.clip(meas.v_last_hist_mps + spread * rng.normal(0, 0.3, 4), 0.0, 35.0),
        np.full(horizon + 1, rng.uniform(5.0, 30.0)))
    return state, GpTerms.of(rng.normal(0, 0.3, horizon + 1), rng.uniform(0, 0.6, horizon + 1))


def mpc_qp(controller: MpcController, state: Measurement, gp: GpTerms) -> dict:
    """The QP the controller's solver gets in ``state`` (:meth:`NativeQp.qp`)."""
    N = controller.settings.horizon_steps
    controller.evaluate(np.zeros((controller.n_av, N)), state, gp)    # sets the parameters
    return controller.solver.qp()


def check_mpc_states(cells, cell, states: int, spread: float, seed: int,
                     default_limit: bool = False) -> collections.Counter:
    """Random states of one cell: each QP solved by the dual active-set method (with the
    controller's options; with ``default_limit`` the solver's own iteration limit) and judged
    against PIQP; the verdicts counted."""
    controller, steps = cells[cell]
    options = dict(controller.settings.solver_options)
    if default_limit:
        options.pop("max_iter", None)
    rng = np.random.default_rng(seed)
    outcomes = collections.Counter()
    for _ in range(states):
        state, gp = random_state(steps[rng.integers(len(steps))], rng, cell[1], spread)
        qp = mpc_qp(controller, state, gp)
        outcomes[verdict(qp, das_solve(qp, **options), reference_solutions(qp))] += 1
    return outcomes


@pytest.mark.parametrize("cell", MPC_CELLS)
def test_random_mpc_states_of_the_scaling_scenario(mpc_cells, cell):
    """States near the closed loop's (gaps and velocities moved by up to a few m, m/s): every
    QP solved with the configured options, and right."""
    outcomes = check_mpc_states(mpc_cells, cell, MPC_STATES, spread=1.0, seed=cell[0])
    assert outcomes == {"ok": MPC_STATES}, outcomes


def test_the_mpc_qp_is_the_controllers(mpc_cells):
    """The QP judged is the one the controller solves: its plan is that QP's solution."""
    controller, steps = mpc_cells[MPC_CELLS[0]]
    plan = controller.solve(steps[2].meas, steps[2].gp, None)
    sol = das_solve(controller.solver.qp())
    assert not plan.failed and sol.status == SOLVED
    np.testing.assert_allclose(plan.x, sol.x, atol=1e-9)
