"""Closed-form GP predictors exported from trained models: numpy and CasADi, no torch.

An exported predictor (``exact.npz`` or ``sparse.npz``) holds, for a zero-mean GP with the ARD
squared-exponential kernel of eq. (5),
``k(a, a') = outputscale * exp(-0.5 * sum(((a - a') / lengthscales) ** 2))``:

``kind``            ``"exact"`` or ``"sparse"``
``points``          (m, d) training inputs (exact) or inducing points (sparse)
``lengthscales``    (d,) one length scale per input (same units as the inputs, m/s here)
``outputscale``     signal variance sigma_f^2
``noise_variance``  Gaussian likelihood variance sigma^2
``alpha``           (m,) mean weights: ``mean(a) = k(a, points) @ alpha``
``var_minus``       (r, m) and ``var_plus`` (q, m): with ``k = k(a, points)``,
                    ``var(a) = outputscale - |var_minus @ k|^2 + |var_plus @ k|^2``

Exact GP (eq. 7): ``alpha = (K + sigma^2 I)^-1 g`` and ``var_minus = L^-1`` with
``L L^T = K + sigma^2 I``; ``var_plus`` is empty. Inducing-point models: ``var_minus = Luu^-1``
(``Luu Luu^T = Kuu``) and ``var_plus`` the inverse Cholesky factor of the posterior precision
of the inducing values, so ``var = kss - k Kuu^-1 k + k Sigma_u k``.

``var`` is the latent function's variance; ``include_noise=True`` adds sigma^2 (the variance of
a new observation, what MATLAB's ``predict`` reports as its standard deviation's square).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

KINDS = ("exact", "sparse")
ARRAY_KEYS = ("points", "lengthscales", "alpha", "var_minus", "var_plus")
SCALAR_KEYS = ("outputscale", "noise_variance")


@dataclasses.dataclass(frozen=True, eq=False)
class GPPredictor:
    """A GP posterior in closed form; see the module docstring for the arrays."""

    kind: str
    points: np.ndarray
    lengthscales: np.ndarray
    outputscale: float
    noise_variance: float
    alpha: np.ndarray
    var_minus: np.ndarray
    var_plus: np.ndarray

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"GP predictor kind {self.kind!r}: expected one of {KINDS}")
        m, d = self.points.shape
        shapes = {"lengthscales": (d,), "alpha": (m,)}
        for key, shape in shapes.items():
            if getattr(self, key).shape != shape:
                raise ValueError(f"GP predictor {key}: shape {getattr(self, key).shape}, "
                                 f"expected {shape}")
        for key in ("var_minus", "var_plus"):
            if getattr(self, key).ndim != 2 or getattr(self, key).shape[1] != m:
                raise ValueError(f"GP predictor {key}: shape {getattr(self, key).shape}, "
                                 f"expected (r, {m})")
        # Inputs scaled by the length scales once, so a call only subtracts and squares.
        object.__setattr__(self, "_scaled_points", self.points / self.lengthscales)
        object.__setattr__(self, "_inv_lengthscales", 1.0 / self.lengthscales)

    @property
    def n_points(self) -> int:
        return self.points.shape[0]

    @property
    def input_dim(self) -> int:
        return self.points.shape[1]

    def cross_kernel(self, x: np.ndarray) -> np.ndarray:
        """``k(x, points)`` for ``x`` of shape (n, d): an (n, m) array."""
        diff = (x * self._inv_lengthscales)[:, None, :] - self._scaled_points[None, :, :]
        return self.outputscale * np.exp(-0.5 * np.einsum("nmd,nmd->nm", diff, diff))

    def predict(self, x, include_noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance at ``x`` (shape (n, d), or (d,) for one point).

        Returns arrays of shape (n,). The variance is the latent function's, plus the noise
        variance when ``include_noise``.
        """
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        k = self.cross_kernel(x)
        mean = k @ self.alpha
        reduce = k @ self.var_minus.T
        var = self.outputscale - np.einsum("nr,nr->n", reduce, reduce)
        if self.var_plus.shape[0]:
            grow = k @ self.var_plus.T
            var = var + np.einsum("nq,nq->n", grow, grow)
        var = np.maximum(var, 0.0)
        if include_noise:
            var = var + self.noise_variance
        return mean, var

    def to_npz(self, path: str | Path) -> None:
        """Save the arrays (``np.savez``; no pickles)."""
        np.savez(
            path, kind=np.array(self.kind),
            **{key: getattr(self, key) for key in ARRAY_KEYS},
            **{key: np.array(getattr(self, key)) for key in SCALAR_KEYS},
        )

    @classmethod
    def from_npz(cls, path: str | Path) -> "GPPredictor":
        """Load and check an exported predictor."""
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("kind", *ARRAY_KEYS, *SCALAR_KEYS) if k not in data.files]
            if missing:
                raise ValueError(f"{path}: exported GP predictor lacks arrays {missing}")
            arrays = {key: np.asarray(data[key], dtype=np.float64) for key in ARRAY_KEYS}
            scalars = {key: float(data[key]) for key in SCALAR_KEYS}
            return cls(kind=str(data["kind"]), **arrays, **scalars)

    def casadi_function(self, include_noise: bool = False, name: str | None = None):
        """The same formulas as a CasADi ``Function``: ``x`` (d x 1) -> ``mean``, ``var``.

        Built on MX with the arrays as constants, so its size does not grow with the number
        of points; ``.map(n)`` evaluates n points at once.
        """
        import casadi as ca

        x = ca.MX.sym("x", self.input_dim)
        scaled = x * ca.DM(self._inv_lengthscales)
        diff = ca.repmat(scaled.T, self.n_points, 1) - ca.DM(self._scaled_points)
        k = self.outputscale * ca.exp(-0.5 * ca.sum2(diff * diff))  # (m x 1)
        mean = ca.dot(ca.DM(self.alpha), k)
        reduce = ca.mtimes(ca.DM(self.var_minus), k)
        var = self.outputscale - ca.sumsqr(reduce)
        if self.var_plus.shape[0]:
            grow = ca.mtimes(ca.DM(self.var_plus), k)
            var = var + ca.sumsqr(grow)
        var = ca.fmax(var, 0.0)
        if include_noise:
            var = var + self.noise_variance
        return ca.Function(name or f"gp_{self.kind}", [x], [mean, var], ["x"], ["mean", "var"])
