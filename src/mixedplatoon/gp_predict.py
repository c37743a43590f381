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
(``Luu Luu^T = Kuu``) and ``var_plus^T var_plus = B^-1`` with ``B = Kuu + Kuf Lambda^-1 Kfu``,
so ``var = kss - k Kuu^-1 k + k B^-1 k`` and ``alpha = B^-1 Kuf Lambda^-1 g``; the sparse stage
(:mod:`mixedplatoon.gp`) exports GPyTorch's SGPR posterior, ``Lambda = sigma^2 I + diag(K - Q)``.

``var`` is the latent function's variance, floored at :data:`MIN_VARIANCE` as GPyTorch does;
``include_noise=True`` adds sigma^2 (the variance of a new observation, what MATLAB's
``predict`` reports as its standard deviation's square).

The GP's input at step k is ``a_{k-1} = (v_H[k-1], v_AV2[k-1])`` (eq. 4), built by
:func:`lagged_inputs`; its output corrects the ARX velocity at k.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

KINDS = ("exact", "sparse")
ARRAY_KEYS = ("points", "lengthscales", "alpha", "var_minus", "var_plus")
SCALAR_KEYS = ("outputscale", "noise_variance")
#: Floor of the latent variance (GPyTorch's ``min_variance`` for float64): rounding can make
#: ``outputscale - |var_minus k|^2 + ...`` slightly negative where the posterior is certain.
MIN_VARIANCE = 1e-10
#: The GP's input columns, in order: measured HV and AV 2 velocity one step back (m/s).
INPUT_NAMES = ("v_hv_prev_mps", "v_av2_prev_mps")


def lagged_inputs(v_hv_mps: np.ndarray, v_av2_mps: np.ndarray) -> np.ndarray:
    """GP inputs ``a_{k-1} = (v_H[k-1], v_AV2[k-1])`` for k = 0 .. n-1, shape (n, 2).

    Row k holds the velocities of sample k-1; row 0 uses the zero history before the first
    sample, the same convention as the free-running ARX (:func:`mixedplatoon.arx.free_run`).
    """
    v_hv = np.asarray(v_hv_mps, dtype=np.float64)
    v_av2 = np.asarray(v_av2_mps, dtype=np.float64)
    if v_hv.shape != v_av2.shape or v_hv.ndim != 1:
        raise ValueError(f"lagged_inputs: v_hv shape {v_hv.shape} and v_av2 shape {v_av2.shape}; "
                         "expected two 1-d arrays of one length")
    inputs = np.zeros((len(v_hv), 2))
    inputs[1:, 0] = v_hv[:-1]
    inputs[1:, 1] = v_av2[:-1]
    return inputs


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
        # One product gives the mean and both variance terms: with e = exp(-0.5 |scaled diff|^2)
        # (so k = outputscale * e), e @ _weights = [mean, var_minus @ k, var_plus @ k], and
        # var = outputscale + (those last columns)^2 @ _signs.
        r, q = self.var_minus.shape[0], self.var_plus.shape[0]
        weights = np.empty((m, 1 + r + q))
        weights[:, 0] = self.alpha
        weights[:, 1:1 + r] = self.var_minus.T
        weights[:, 1 + r:] = self.var_plus.T
        object.__setattr__(self, "_weights", self.outputscale * weights)
        object.__setattr__(self, "_signs", np.concatenate([-np.ones(r), np.ones(q)]))
        object.__setattr__(self, "_neg_half", np.full(d, -0.5))
        object.__setattr__(self, "_point_shape", (d,))
        object.__setattr__(self, "_row_shape", (1, d))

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
        x = np.asarray(x, dtype=np.float64)
        if x.shape == self._point_shape or x.shape == self._row_shape:
            return self._predict_one(x.reshape(-1), include_noise)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.input_dim:
            raise ValueError(f"GP predictor: input of shape {x.shape}, expected (n, "
                             f"{self.input_dim}) or ({self.input_dim},)")
        # A few whole-array operations only: a small call is dominated by their overhead.
        diff = (x * self._inv_lengthscales)[:, None, :] - self._scaled_points
        diff *= diff
        weights = np.exp(diff @ self._neg_half)  # (n, m): k / outputscale
        projected = weights @ self._weights
        mean = projected[:, 0]
        terms = projected[:, 1:]
        terms *= terms
        var = terms @ self._signs
        var += self.outputscale
        np.maximum(var, MIN_VARIANCE, out=var)
        if include_noise:
            var += self.noise_variance
        return mean, var

    def _predict_one(self, x: np.ndarray, include_noise: bool) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` for one point ``x`` (d,): the same formulas, fewer array operations
        (the MPC and the simulated HV call it once per step)."""
        diff = self._scaled_points - x * self._inv_lengthscales
        diff *= diff
        projected = np.exp(diff @ self._neg_half) @ self._weights
        terms = projected[1:]
        var = max(float(np.dot(terms * terms, self._signs)) + self.outputscale, MIN_VARIANCE)
        if include_noise:
            var += self.noise_variance
        return projected[:1], np.array([var])

    def to_npz(self, path: str | Path) -> None:
        """Save the arrays (``np.savez``; no pickles)."""
        np.savez(
            path, kind=np.array(self.kind),
            **{key: getattr(self, key) for key in ARRAY_KEYS},
            **{key: np.array(getattr(self, key)) for key in SCALAR_KEYS},
        )

    @classmethod
    def from_npz(cls, path: str | Path) -> GPPredictor:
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
        var = ca.fmax(var, MIN_VARIANCE)
        if include_noise:
            var = var + self.noise_variance
        return ca.Function(name or f"gp_{self.kind}", [x], [mean, var], ["x"], ["mean", "var"])
