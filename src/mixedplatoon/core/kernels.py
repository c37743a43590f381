"""The squared-exponential (SE) kernel of eq. (5), numpy, float64: the package's one definition.

``k(a, b) = outputscale * exp(-0.5 * r^2)`` with ``r^2 = sum_j ((a_j - b_j) / l_j)^2``, the
squared distance scaled by the length scales ``l_j`` (ARD: one per input; isotropic: one
shared ``l``). Inputs and length scales are velocities here (m/s), so ``r^2`` is
dimensionless; ``outputscale`` is the signal variance sigma_f^2 (m^2/s^2), 1 for the
unit-variance kernel of the constant-mean GP (:mod:`mixedplatoon.models.constant_mean_gp`).

:func:`se_kernel` is the formula; the helpers give it ``r^2`` in the forms the callers need:
:func:`squared_distances` (all pairs, unscaled: the isotropic users divide by ``l^2``) and
:class:`ScaledPoints` (fixed points divided by their ARD length scales once, so a call only
subtracts and squares: the exported predictors' fast path).

Two backends stay apart for what numpy cannot do, with the same formula: the sparse fit's
kernel is torch (autograd through it, :mod:`mixedplatoon.models.gp_export`), the controller's is a
CasADi expression (:func:`mixedplatoon.models.gp_predict.gp_batch_function`).
"""

from __future__ import annotations

import numpy as np


def se_kernel(sq_scaled_distances: np.ndarray, outputscale: float = 1.0,
              out: np.ndarray | None = None) -> np.ndarray:
    """The SE kernel from squared scaled distances: ``outputscale * exp(-0.5 * r^2)``.

    Parameters
    ----------
    sq_scaled_distances : array
        ``r^2``, squared distances divided by the squared length scales (dimensionless, >= 0).
    outputscale
        signal variance sigma_f^2 (m^2/s^2); 1 gives the unit-variance kernel (and skips the
        multiplication, which would be exact anyway).
    out : array, optional
        where to write the result (may be ``sq_scaled_distances`` itself: no new array).

    Returns
    -------
    array
        the kernel values, the shape of ``sq_scaled_distances``.
    """
    out = np.multiply(sq_scaled_distances, -0.5, out=out)
    np.exp(out, out=out)
    if outputscale != 1.0:
        np.multiply(out, outputscale, out=out)
    return out


def squared_distances(a, b) -> np.ndarray:
    """``|a_i - b_j|^2`` (units of the inputs squared) for a (n, d) and b (m, d): (n, m).

    By ``|a|^2 + |b|^2 - 2 a b^T`` (one matrix product), clipped at 0 where rounding makes it
    negative.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return np.maximum(d2, 0.0)


class ScaledPoints:
    """Fixed points (m, d) of an ARD SE kernel, divided by their length scales (d,) once.

    ``r^2(x, points) = sum_j (x_j / l_j - points_j / l_j)^2``, with ``x_j / l_j`` taken as
    ``x_j * (1 / l_j)``.
    """

    def __init__(self, points: np.ndarray, lengthscales: np.ndarray):
        self.scaled = points / lengthscales
        self.inv_lengthscales = 1.0 / lengthscales
        self._neg_half = np.full(points.shape[1], -0.5)

    def differences(self, x: np.ndarray) -> np.ndarray:
        """``x_j / l_j - points_j / l_j`` for ``x`` (n, d): an (n, m, d) array."""
        return (x * self.inv_lengthscales)[:, None, :] - self.scaled

    def unit_kernel(self, x: np.ndarray) -> np.ndarray:
        """``k(x, points)`` at outputscale 1 for ``x`` (n, d): an (n, m) array.

        :func:`se_kernel` of :meth:`differences` squared, with its ``-0.5`` folded into the
        sum over the inputs (one matrix product instead of a sum and a product: a small call
        is dominated by the number of whole-array operations). Halving is exact, so the bits
        are :func:`se_kernel`'s.
        """
        diff = self.differences(x)
        diff *= diff
        return np.exp(diff @ self._neg_half)
