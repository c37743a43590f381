"""PIQP through its own Python package (solver ``piqp_native``): set up once, updated each step.

Why not CasADi's ``piqp`` plugin: CasADi 3.8 bundles an older PIQP that, on the scaling stage's
recorded problems, reports "primal infeasible" on problems whose slacks make them feasible (one
step in 60 at 2 AVs N = 30 and at 5 AVs N = 30), and that accepts only some of PIQP's settings.
The package's PIQP 0.7 solves the same problems, and from a constant KKT pattern.

The controller's QPs have a Hessian and constraint Jacobian that do not depend on the parameters
``theta`` (the measurements and GP terms enter the linear cost and the constraints' constants
only; :func:`affine_parts` checks it). So the matrices are evaluated once, PIQP is set up once
(ordering, symbolic factorisation) and each step updates only the vectors::

    min 1/2 w' H w + c(theta)' w   s.t.   lbg <= J w + g0(theta) <= ubg,   lbx <= w <= ubx

with the rows where ``lbg == ubg`` passed as PIQP's equalities, the others as its two-sided
inequalities. :class:`NativePiqp` has the interface of a bound CasADi solver
(:class:`~mixedplatoon.casadi_util.Bound`): ``args``, ``res``, a call, ``stats()``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import casadi as ca
import numpy as np
import piqp
import scipy.sparse as sp

from mixedplatoon.casadi_util import Bound, bindable_array
from mixedplatoon.mpc_problem import QpProblem

#: Inputs and outputs, named as CasADi's qpsol names them.
SOLVER_INPUTS = ("p", "lbx", "ubx", "lbg", "ubg", "x0", "lam_x0", "lam_g0")
SOLVER_OUTPUTS = ("x", "lam_x", "lam_g")


def _constant_csc(expr: ca.SX, symbols: list[ca.SX], what: str) -> sp.csc_matrix:
    """``expr`` as a scipy CSC matrix; refused when it depends on ``symbols``."""
    for symbol in symbols:
        if ca.depends_on(expr, symbol):
            raise ValueError(f"piqp_native: the QP's {what} depends on its parameters; it must "
                             "be constant (set up once, updated each step)")
    value = ca.Function("constant", [], [expr])()["o0"]
    return sp.csc_matrix(value.sparse())


def affine_parts(problem: QpProblem) -> tuple[sp.csc_matrix, sp.csc_matrix, ca.Function]:
    """The QP's constant Hessian ``H`` and Jacobian ``J`` (CSC), and ``theta -> (c, g0)``:
    the cost's gradient and the constraints at ``w = 0``."""
    w, theta = problem.x, problem.p
    hessian = ca.hessian(problem.f, w)[0]
    jacobian = ca.jacobian(problem.g, w)
    H = _constant_csc(hessian, [w, theta], "Hessian")
    J = _constant_csc(jacobian, [w, theta], "constraint Jacobian")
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


class NativePiqp:
    """PIQP on one :class:`~mixedplatoon.mpc_problem.QpProblem`, with a bound solver's interface.

    ``options`` are PIQP settings (:func:`piqp_settings`), and ``retry`` (optional; one mapping
    or a list) the settings each further attempt changes, in turn, while the attempts before it
    stop without a solution (an iteration limit, a numerical failure): where PIQP stalls near
    its tolerances depends on its regularisation and tolerances, so an attempt with another
    floor or gap tolerance often converges in a few dozen iterations.
    ``args`` (``p, lbx, ubx, lbg, ubg``; ``x0, lam_x0, lam_g0`` are accepted and unused: PIQP is
    an interior-point method and starts from its own point) are read at every call; ``res``
    holds the solution and CasADi-convention multipliers (``lam_g = z_u - z_l`` on the
    inequalities, ``y`` on the equalities; positive where an upper bound is active).
    Which rows are equalities is fixed at construction, from ``lbg == ubg`` there.
    """

    def __init__(self, problem: QpProblem, options: Mapping[str, object],
                 args: Mapping[str, np.ndarray] | None = None,
                 res: Mapping[str, np.ndarray] | None = None):
        sizes = {"p": problem.layout.size, "lbx": problem.n_x, "ubx": problem.n_x,
                 "lbg": problem.n_g, "ubg": problem.n_g, "x0": problem.n_x,
                 "lam_x0": problem.n_x, "lam_g0": problem.n_g, "x": problem.n_x,
                 "lam_x": problem.n_x, "lam_g": problem.n_g}
        args, res = args or {}, res or {}
        self.args = {n: bindable_array(args.get(n), sizes[n], f"piqp_native {n!r}")
                     for n in SOLVER_INPUTS}
        self.res = {n: bindable_array(res.get(n), sizes[n], f"piqp_native {n!r}")
                    for n in SOLVER_OUTPUTS}
        H, J, linear = affine_parts(problem)
        self._H = sp.triu(H, format="csc")
        equality = self.args["lbg"] == self.args["ubg"]
        self._eq_rows, self._ineq_rows = np.flatnonzero(equality), np.flatnonzero(~equality)
        J = sp.csr_matrix(J)
        self._A = sp.csc_matrix(J[self._eq_rows])
        self._G = sp.csc_matrix(J[self._ineq_rows])
        self._affine = Bound.bind(linear, args={"p": self.args["p"]})
        options = dict(options)
        retries = options.pop("retry", [])
        if isinstance(retries, Mapping):
            retries = [retries]
        # Each attempt: its settings and its PIQP solver (set up at its first use).
        self._attempts = [[options, None]] + [[{**options, **dict(r)}, None] for r in retries]
        self._stats: dict = {}

    def _vectors(self) -> dict:
        """PIQP's vectors at the current ``args`` (PIQP copies what it is given)."""
        self._affine()
        g0, eq, ineq = self._affine.res["g0"], self._eq_rows, self._ineq_rows
        lbg, ubg = self.args["lbg"], self.args["ubg"]
        return {"c": self._affine.res["c"], "b": lbg[eq] - g0[eq], "h_l": lbg[ineq] - g0[ineq],
                "h_u": ubg[ineq] - g0[ineq], "x_l": self.args["lbx"], "x_u": self.args["ubx"]}

    def _solve(self, attempt: list, v: Mapping[str, np.ndarray]):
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

    def __call__(self) -> None:
        """Solve with each attempt's settings in turn until one solves the problem
        (``stats()["return_status"]`` names every attempt made)."""
        started = time.perf_counter()
        v = self._vectors()
        statuses, iterations = [], 0
        for attempt in self._attempts:
            status, result = self._solve(attempt, v)
            statuses.append(status.name)
            iterations += int(result.info.iter)
            if status == piqp.PIQP_SOLVED:
                break
        self.res["x"][:] = result.x
        self.res["lam_x"][:] = result.z_bu - result.z_bl
        self.res["lam_g"][self._eq_rows] = result.y
        self.res["lam_g"][self._ineq_rows] = result.z_u - result.z_l
        self._stats = {"success": status == piqp.PIQP_SOLVED,
                       "return_status": "; retry: ".join(statuses),
                       "attempts": len(statuses), "iter_count": iterations,
                       "t_wall_total": time.perf_counter() - started}

    def stats(self) -> dict:
        return dict(self._stats)

