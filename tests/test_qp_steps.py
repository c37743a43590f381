"""The dual active-set QP solver's steps (issue 22): a step whose direction the Schur
complement's rounding spoils is computed again from the active set's KKT matrix, so the active
constraints stay on their bounds along it (the cause of the random soak's cycling: the step's
multipliers and the added constraint's rate decided by ``S``'s rounding)."""

from __future__ import annotations

import numpy as np

from mixedplatoon.control import qp_active_set_iterations, qp_active_set_schur
from test_qp_properties import Shape, assert_solves, one_blas_thread, random_qp  # noqa: F401


def test_a_step_spoilt_by_the_schur_complement_is_taken_from_the_kkt_matrix(monkeypatch):
    """Every solve with ``S`` spoilt by a relative 1e-4 (as ``S``'s rounding does where it is
    ill-conditioned): the members' rates along each step the solver takes stay within
    DIRECTION_RATIO of the added constraint's rate, beyond rounding (the step came from the
    active set's KKT matrix), and the answer is right."""
    original_solve = qp_active_set_schur.ActiveSet.solve
    original_direction = qp_active_set_iterations.Solve.direction

    def spoilt_solve(self, rhs):
        r = original_solve(self, rhs)
        return r * (1.0 + 1e-4 * np.random.default_rng(len(r)).standard_normal(len(r)))

    off = []

    def direction(self, p, y_p, y_p_size):
        d = original_direction(self, p, y_p, y_p_size)
        if self.W.size:
            rates = self.change(d.z[:self.qp.n_base], d.ds)[self.W.ids[:self.W.size]]
            noise = qp_active_set_iterations.NOISE * (y_p_size + np.abs(d.r) @ self.W.sizes[
                :self.W.size])
            off.append(max(np.abs(rates).max() - noise, 0.0) / max(abs(d.rate), 1e-300))
        return d

    monkeypatch.setattr(qp_active_set_schur.ActiveSet, "solve", spoilt_solve)
    monkeypatch.setattr(qp_active_set_iterations.Solve, "direction", direction)
    for seed in range(3):
        assert_solves(random_qp(Shape(30, 4, 60, 3.0, 3, False, 0.0, 1.0), seed))
    assert off
    assert max(off) <= qp_active_set_iterations.DIRECTION_RATIO
