"""QP solvers called natively, set up once and updated each step: PIQP through its own Python
package (solver ``piqp_native``) and the dual active-set method of
:mod:`mixedplatoon.control.qp_active_set` (solver ``dual_active_set``).

Why not CasADi's ``piqp`` plugin: CasADi 3.8 bundles an older PIQP that, on the scaling stage's
recorded problems, reports "primal infeasible" on problems whose slacks make them feasible (one
step in 60 at 2 AVs N = 30 and at 5 AVs N = 30), and that accepts only some of PIQP's settings.
The package's PIQP 0.7 solves the same problems, and from a constant KKT pattern.

The controller's QPs have a Hessian and constraint Jacobian that do not depend on the parameters
``theta`` (the measurements and GP terms enter the linear cost and the constraints' constants
only; :func:`affine_parts` checks it). So the matrices are evaluated once, the solver is set up
once (PIQP: ordering, symbolic factorisation; the active-set method: the factorised KKT matrix
of the equalities) and each step updates only the vectors::

    min 1/2 w' H w + c(theta)' w   s.t.   lbg <= J w + g0(theta) <= ubg,   lbx <= w <= ubx

with the rows where ``lbg == ubg`` passed as equalities, the others as two-sided inequalities.
Both solvers have the interface of a bound CasADi solver
(:class:`~mixedplatoon.core.casadi_util.Bound`): ``args``, ``res``, a call, ``stats()``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping

import casadi as ca
import numpy as np
import piqp
import scipy.sparse as sp

from mixedplatoon.control.mpc_problem import QpProblem
from mixedplatoon.control.qp_active_set import SOLVED, DualActiveSet
from mixedplatoon.core.casadi_util import Bound, bindable_array

#: Inputs and outputs, named as CasADi's qpsol names them.
SOLVER_INPUTS = ("p", "lbx", "ubx", "lbg", "ubg", "x0", "lam_x0", "lam_g0")
SOLVER_OUTPUTS = ("x", "lam_x", "lam_g")


def _constant_csc(expr: ca.SX, symbols: list[ca.SX], what: str, solver: str) -> sp.csc_matrix:
    """``expr`` as a scipy CSC matrix; refused when it depends on ``symbols``."""
    for symbol in symbols:
        if ca.depends_on(expr, symbol):
            raise ValueError(f"{solver}: the QP's {what} depends on its parameters; it must "
                             "be constant (set up once, updated each step)")
    value = ca.Function("constant", [], [expr])()["o0"]
    return sp.csc_matrix(value.sparse())


def affine_parts(problem: QpProblem, solver: str = "native solver"
                 ) -> tuple[sp.csc_matrix, sp.csc_matrix, ca.Function]:
    """The QP's constant Hessian ``H`` and Jacobian ``J`` (CSC), and ``theta -> (c, g0)``:
    the cost's gradient and the constraints at ``w = 0``; ``solver`` names the one that needs
    them in the refusal of parameter-dependent matrices."""
    w, theta = problem.x, problem.p
    hessian = ca.hessian(problem.f, w)[0]
    jacobian = ca.jacobian(problem.g, w)
    H = _constant_csc(hessian, [w, theta], "Hessian", solver)
    J = _constant_csc(jacobian, [w, theta], "constraint Jacobian", solver)
    zero = ca.DM.zeros(w.shape)
    linear = ca.Function("affine", [theta], [ca.substitute(ca.gradient(problem.f, w), w, zero),
                                             ca.substitute(problem.g, w, zero)],
                         ["p"], ["c", "g0"])
    return H, J, linear


def piqp_settings(solver, options: Mapping[str, object]) -> None:
    """Write ``options`` (PIQP settings by name; ``kkt_solver`` by its name) to
    ``solver.settings``; an unknown name is refused with the valid ones."""
    settings = solver.settings
    valid = sorted(k for k in dir(settings) if not k.startswith("_"))
    for key, value in options.items():
        if key not in valid:
            raise ValueError(f"control parameter 'solver_options.piqp_native': unknown PIQP "
                             f"setting {key!r}; expected one of {valid}")
        if key == "kkt_solver":
            value = getattr(piqp.KKTSolver, str(value))
        setattr(settings, key, value)


@dataclasses.dataclass(frozen=True)
class NativeResult:
    """One solve of a native solver: the solution (None when it failed) in CasADi's sign
    convention, ``y`` on the equality rows, ``z`` on the inequality rows."""

    success: bool
    status: str
    iterations: int
    attempts: int = 1
    x: np.ndarray | None = None
    lam_x: np.ndarray | None = None
    y: np.ndarray | None = None
    z: np.ndarray | None = None


class NativeQp:
    """A :class:`~mixedplatoon.control.mpc_problem.QpProblem` for a solver set up once, with a bound
    solver's interface. Subclasses set :attr:`name` and implement :meth:`_solve`.

    ``args`` (``p, lbx, ubx, lbg, ubg``; ``x0, lam_x0, lam_g0`` are accepted and unused: both
    solvers start from their own point) are read at every call; ``res`` holds the solution and
    CasADi-convention multipliers (``lam_g`` positive where an upper bound is active), and
    keeps the last solution when a solve fails. Which rows are equalities is fixed at
    construction, from ``lbg == ubg`` there. ``parts`` are the problem's
    :func:`affine_parts` where another solver has them already (:meth:`sibling`).
    """

    name = ""

    def __init__(self, problem: QpProblem, options: Mapping[str, object],
                 args: Mapping[str, np.ndarray] | None = None,
                 res: Mapping[str, np.ndarray] | None = None,
                 parts: tuple[sp.csc_matrix, sp.csc_matrix, ca.Function] | None = None):
        sizes = {"p": problem.layout.size, "lbx": problem.n_x, "ubx": problem.n_x,
                 "lbg": problem.n_g, "ubg": problem.n_g, "x0": problem.n_x,
                 "lam_x0": problem.n_x, "lam_g0": problem.n_g, "x": problem.n_x,
                 "lam_x": problem.n_x, "lam_g": problem.n_g}
        args, res = args or {}, res or {}
        self.args = {n: bindable_array(args.get(n), sizes[n], f"{self.name} {n!r}")
                     for n in SOLVER_INPUTS}
        self.res = {n: bindable_array(res.get(n), sizes[n], f"{self.name} {n!r}")
                    for n in SOLVER_OUTPUTS}
        self.problem = problem
        self._parts = parts or affine_parts(problem, self.name)
        H, J, linear = self._parts
        self._H = sp.triu(H, format="csc")
        equality = self.args["lbg"] == self.args["ubg"]
        self._eq_rows, self._ineq_rows = np.flatnonzero(equality), np.flatnonzero(~equality)
        J = sp.csr_matrix(J)
        self._A = sp.csc_matrix(J[self._eq_rows])
        self._G = sp.csc_matrix(J[self._ineq_rows])
        self._affine = Bound.bind(linear, args={"p": self.args["p"]})
        self._stats: dict = {}

    def _vectors(self) -> dict:
        """The solver's vectors at the current ``args`` (the solvers copy what they read)."""
        self._affine()
        g0, eq, ineq = self._affine.res["g0"], self._eq_rows, self._ineq_rows
        lbg, ubg = self.args["lbg"], self.args["ubg"]
        return {"c": self._affine.res["c"], "b": lbg[eq] - g0[eq], "h_l": lbg[ineq] - g0[ineq],
                "h_u": ubg[ineq] - g0[ineq], "x_l": self.args["lbx"], "x_u": self.args["ubx"]}

    def _solve(self, v: Mapping[str, np.ndarray]) -> NativeResult:
        raise NotImplementedError

    def sibling(self, name: str, options: Mapping[str, object]) -> NativeQp:
        """The native solver ``name`` with ``options`` on this solver's problem and arrays
        (``args``, ``res``), set up from its constant matrices (not evaluated again)."""
        return NATIVE_QP_SOLVERS[name](self.problem, options, self.args, self.res, self._parts)

    def qp(self) -> dict[str, np.ndarray | sp.csc_matrix]:
        """The QP of the current ``args`` as the solvers take it: ``H`` (upper triangle),
        ``A`` (the equality rows), ``G`` (the others), and the vectors ``c, b, h_l, h_u,
        x_l, x_u`` (copies)."""
        vectors = {name: np.array(value, dtype=np.float64)
                   for name, value in self._vectors().items()}
        return {"H": self._H, "A": self._A, "G": self._G, **vectors}

    def __call__(self) -> None:
        """Solve the problem of the current ``args`` into ``res``."""
        started = time.perf_counter()
        result = self._solve(self._vectors())
        if result.x is not None:
            self.res["x"][:] = result.x
            self.res["lam_x"][:] = result.lam_x
            self.res["lam_g"][self._eq_rows] = result.y
            self.res["lam_g"][self._ineq_rows] = result.z
        self._stats = {"success": result.success, "return_status": result.status,
                       "attempts": result.attempts, "iter_count": result.iterations,
                       "t_wall_total": time.perf_counter() - started}

    def stats(self) -> dict:
        return dict(self._stats)


class NativePiqp(NativeQp):
    """PIQP (solver ``piqp_native``).

    ``options`` are PIQP settings (:func:`piqp_settings`), and ``retry`` (optional; one mapping
    or a list) the settings each further attempt changes, in turn, while the attempts before it
    stop without a solution (an iteration limit, a numerical failure): where PIQP stalls near
    its tolerances depends on its regularisation and tolerances, so an attempt with another
    floor or gap tolerance often converges in a few dozen iterations. ``stats()
    ["return_status"]`` names every attempt made.
    """

    name = "piqp_native"

    def __init__(self, problem: QpProblem, options: Mapping[str, object],
                 args: Mapping[str, np.ndarray] | None = None,
                 res: Mapping[str, np.ndarray] | None = None,
                 parts: tuple[sp.csc_matrix, sp.csc_matrix, ca.Function] | None = None):
        super().__init__(problem, options, args, res, parts)
        options = dict(options)
        retries = options.pop("retry", [])
        if isinstance(retries, Mapping):
            retries = [retries]
        # Each attempt: its settings and its PIQP solver (set up at its first use).
        self._attempts = [[options, None]] + [[{**options, **dict(r)}, None] for r in retries]

    def _attempt(self, attempt: list, v: Mapping[str, np.ndarray]):
        """One attempt on the vectors ``v``: set up at its first use, updated after."""
        settings, solver = attempt
        if solver is None:
            attempt[1] = solver = piqp.SparseSolver()
            piqp_settings(solver, settings)
            solver.setup(self._H, v["c"], self._A, v["b"], self._G, v["h_l"], v["h_u"],
                         v["x_l"], v["x_u"])
        else:
            solver.update(c=v["c"], b=v["b"], h_l=v["h_l"], h_u=v["h_u"], x_l=v["x_l"],
                          x_u=v["x_u"])
        return solver.solve(), solver.result

    def _solve(self, v: Mapping[str, np.ndarray]) -> NativeResult:
        """Each attempt's settings in turn until one solves the problem."""
        statuses, iterations = [], 0
        for attempt in self._attempts:
            status, result = self._attempt(attempt, v)
            statuses.append(status.name)
            iterations += int(result.info.iter)
            if status == piqp.PIQP_SOLVED:
                break
        return NativeResult(status == piqp.PIQP_SOLVED, "; retry: ".join(statuses), iterations,
                            attempts=len(statuses), x=result.x, lam_x=result.z_bu - result.z_bl,
                            y=result.y, z=result.z_u - result.z_l)


class NativeActiveSet(NativeQp):
    """The dual active-set method of :mod:`mixedplatoon.control.qp_active_set` (solver
    ``dual_active_set``). ``options``: ``tol`` (violation accepted, as a distance: rows
    normalised, :class:`~mixedplatoon.control.qp_active_set.DualActiveSet`) and ``max_iter`` (steps
    per solve); others are refused by name."""

    name = "dual_active_set"
    OPTIONS = ("tol", "max_iter")

    def __init__(self, problem: QpProblem, options: Mapping[str, object],
                 args: Mapping[str, np.ndarray] | None = None,
                 res: Mapping[str, np.ndarray] | None = None,
                 parts: tuple[sp.csc_matrix, sp.csc_matrix, ca.Function] | None = None):
        super().__init__(problem, options, args, res, parts)
        unknown = sorted(set(options) - set(self.OPTIONS))
        if unknown:
            raise ValueError(f"control parameter 'solver_options.{self.name}': unknown "
                             f"option(s) {unknown}; expected some of {list(self.OPTIONS)}")
        self._options = dict(options)
        self._solver: DualActiveSet | None = None

    def _solve(self, v: Mapping[str, np.ndarray]) -> NativeResult:
        if self._solver is None:
            self._solver = DualActiveSet(self._H, self._A, self._G, v["x_l"], v["x_u"],
                                         v["h_u"], **self._options)
        solution = self._solver.solve(v["c"], v["b"], v["h_l"], v["h_u"], v["x_l"], v["x_u"])
        return NativeResult(solution.status == SOLVED, solution.status, solution.iterations,
                            x=solution.x, lam_x=solution.z_x, y=solution.y, z=solution.z)


#: The native solvers by name.
NATIVE_QP_SOLVERS = {cls.name: cls for cls in (NativePiqp, NativeActiveSet)}
