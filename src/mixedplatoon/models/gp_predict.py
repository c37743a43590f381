"""Closed-form GP predictors exported from trained models: numpy and CasADi, no torch.

An exported predictor (``exact.npz`` or ``sparse.npz``) holds, for a GP with a constant mean
(zero for the paper's eq. 5-7; the authors' plant GP has one) and the ARD
squared-exponential kernel of eq. (5) (an isotropic kernel repeats its length scale),
``k(a, a') = outputscale * exp(-0.5 * sum(((a - a') / lengthscales) ** 2))``:

``kind``            ``"exact"`` or ``"sparse"``
``points``          (m, d) training inputs (exact) or inducing points (sparse)
``lengthscales``    (d,) one length scale per input (same units as the inputs, m/s here)
``outputscale``     signal variance sigma_f^2
``noise_variance``  Gaussian likelihood variance sigma^2
``alpha``           (m,) mean weights: ``mean(a) = mean_offset + k(a, points) @ alpha``
``mean_offset``     the constant prior mean beta (m/s; 0 for a zero-mean GP)
``var_minus``       (r, m) and ``var_plus`` (q, m): with ``k = k(a, points)``,
                    ``var(a) = outputscale - |var_minus @ k|^2 + |var_plus @ k|^2``

Exact GP (eq. 7): ``alpha = (K + sigma^2 I)^-1 g`` and ``var_minus = L^-1`` with
``L L^T = K + sigma^2 I``; ``var_plus`` is empty. Inducing-point models: ``var_minus = Luu^-1``
(``Luu Luu^T = Kuu``) and ``var_plus^T var_plus = B^-1`` with ``B = Kuu + Kuf Lambda^-1 Kfu``,
so ``var = kss - k Kuu^-1 k + k B^-1 k`` and ``alpha = B^-1 Kuf Lambda^-1 g``; the sparse stage
(:mod:`mixedplatoon.models.gp`) exports GPyTorch's SGPR posterior, ``Lambda = sigma^2 I + diag(K -
Q)``.

``var`` is the latent function's variance, floored at :data:`MIN_VARIANCE` as GPyTorch does;
``include_noise=True`` adds sigma^2 (the variance of a new observation, what MATLAB's
``predict`` reports as its standard deviation's square).

The GP's input at step k is ``a_{k-1} = (v_H[k-1], v_AV2[k-1])`` (eq. 4), built by
:func:`lagged_inputs`; its output corrects the ARX velocity at k.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np

from mixedplatoon.core.artifacts import open_npz
from mixedplatoon.core.kernels import ScaledPoints, se_kernel

KINDS = ("exact", "sparse")
ARRAY_KEYS = ("points", "lengthscales", "alpha", "var_minus", "var_plus")
SCALAR_KEYS = ("outputscale", "noise_variance", "mean_offset")
#: Floor of the latent variance (GPyTorch's ``min_variance`` for float64): rounding can make
#: ``outputscale - |var_minus k|^2 + ...`` slightly negative where the posterior is certain.
MIN_VARIANCE = 1e-10
#: The GP's input columns, in order: measured HV and AV 2 velocity one step back (m/s).
INPUT_NAMES = ("v_hv_prev_mps", "v_av2_prev_mps")


def lagged_inputs(v_hv_mps: np.ndarray, v_av2_mps: np.ndarray) -> np.ndarray:
    """GP inputs ``a_{k-1} = (v_H[k-1], v_AV2[k-1])`` for k = 0 .. n-1, shape (n, 2).

    Row k holds the velocities of sample k-1; row 0 uses the zero history before the first
    sample, the same convention as the free-running ARX (:func:`mixedplatoon.models.arx.free_run`).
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
    mean_offset: float = 0.0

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

    # Derived once, on first use (the fields are frozen; these are functions of them).
    @functools.cached_property
    def _scaled(self) -> ScaledPoints:
        return ScaledPoints(self.points, self.lengthscales)

    @functools.cached_property
    def _weights(self) -> np.ndarray:
        """One product gives the mean and both variance terms: with e = exp(-0.5 |scaled
        diff|^2) (so k = outputscale * e), e @ _weights = [mean, var_minus @ k, var_plus @ k],
        and var = outputscale + (those last columns)^2 @ _signs."""
        m = self.points.shape[0]
        r, q = self.var_minus.shape[0], self.var_plus.shape[0]
        weights = np.empty((m, 1 + r + q))
        weights[:, 0] = self.alpha
        weights[:, 1:1 + r] = self.var_minus.T
        weights[:, 1 + r:] = self.var_plus.T
        return self.outputscale * weights

    @functools.cached_property
    def _signs(self) -> np.ndarray:
        r, q = self.var_minus.shape[0], self.var_plus.shape[0]
        return np.concatenate([-np.ones(r), np.ones(q)])

    @property
    def n_points(self) -> int:
        return self.points.shape[0]

    @property
    def input_dim(self) -> int:
        return self.points.shape[1]

    def cross_kernel(self, x: np.ndarray) -> np.ndarray:
        """``k(x, points)`` for ``x`` of shape (n, d): an (n, m) array."""
        return self.outputscale * self._kernel_weights(x)

    def mean_one(self, x0: float, x1: float) -> float:
        """Posterior mean at the single input ``(x0, x1)``: ``mean_offset + k(x, points) @ alpha``.

        The simulated human needs only the mean, so it does not pay for the variance (for the
        exact GP a triangular solve over every training point).
        """
        return self.mean_offset + float(self.cross_kernel(np.array([[x0, x1]]))[0] @ self.alpha)

    def predict(self, x, include_noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance at ``x`` (shape (n, d), or (d,) for one point).

        Returns arrays of shape (n,). The variance is the latent function's, plus the noise
        variance when ``include_noise``.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.input_dim:
            raise ValueError(f"GP predictor: input of shape {x.shape}, expected (n, "
                             f"{self.input_dim}) or ({self.input_dim},)")
        return self._moments(self._kernel_weights(x) @ self._weights, include_noise)

    def predict_one(self, x: np.ndarray, include_noise: bool = False) -> tuple[float, float]:
        """:meth:`predict` at the single input ``x`` (d,), to the bit: its mean and variance.

        The product with the variance weights (for an exact GP an (m, m) matrix, ``L^-1``,
        read from memory at every call) is taken by blocks of columns
        (:class:`TriangularProduct`), each over the rows where its columns are not zero: about
        half the matrix for a triangular ``L^-1``. The blocks are used only once they give the
        full product's bits on probe points (a BLAS that sums in other blocks gets the full
        product).
        """
        weights = self._kernel_weights(np.asarray(x, dtype=np.float64).reshape(1, -1))
        product = self._one_point_product
        projected = product(weights) if product is not None else weights @ self._weights
        mean, var = self._moments(projected, include_noise)
        return float(mean[0]), float(var[0])

    @functools.cached_property
    def _one_point_product(self) -> TriangularProduct | None:
        """The blocked product of :meth:`predict_one`, or None where it saves little or does
        not give the full product's bits on the probe points (the GP's first points and
        random ones around them)."""
        product = TriangularProduct(self._weights)
        if product.saving < 0.25:
            return None
        rng = np.random.default_rng(0)
        low, high = self.points.min(axis=0), self.points.max(axis=0)
        probes = np.vstack([self.points[:8],
                            low + (high - low) * rng.uniform(-0.3, 1.3, (24, len(low)))])
        for weights in self._kernel_weights(probes):
            if not np.array_equal(product(weights[None, :]), weights[None, :] @ self._weights):
                return None
        return product

    def _kernel_weights(self, x: np.ndarray) -> np.ndarray:
        """``k(x, points) / outputscale`` for ``x`` of shape (n, d): an (n, m) array."""
        return self._scaled.unit_kernel(x)

    def _moments(self, projected: np.ndarray, include_noise: bool
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance from ``_kernel_weights(x) @ _weights`` (n, 1 + r + q)."""
        mean = projected[:, 0]
        mean += self.mean_offset
        terms = projected[:, 1:]
        terms *= terms
        var = terms @ self._signs
        var += self.outputscale
        np.maximum(var, MIN_VARIANCE, out=var)
        if include_noise:
            var += self.noise_variance
        return mean, var

    def to_npz(self, path: str | Path) -> None:
        """Save the arrays (``np.savez``; no pickles)."""
        np.savez(
            path, kind=np.array(self.kind),
            **{key: getattr(self, key) for key in ARRAY_KEYS},
            **{key: np.array(getattr(self, key)) for key in SCALAR_KEYS},
        )

    @classmethod
    def from_npz(cls, path: str | Path) -> GPPredictor:
        """Load and check an exported predictor; a file that is not one (truncated, not a
        zip archive, a missing array) is a ValueError naming the file."""
        with open_npz(path, "exported GP predictor (.npz)", "the gp stage",
                      ("kind", *ARRAY_KEYS, *SCALAR_KEYS)) as data:
            arrays = {key: np.asarray(data[key], dtype=np.float64) for key in ARRAY_KEYS}
            scalars = {key: float(data[key]) for key in SCALAR_KEYS}
            return cls(kind=str(data["kind"]), **arrays, **scalars)


class TriangularProduct:
    """``w @ matrix`` for one row ``w`` (1, m), by blocks of :attr:`BLOCK` columns, each over
    only its leading rows, past which its columns are zero (rounded up to a multiple of the
    block): the same sums as numpy's full product where the BLAS adds the rows of its
    matrix-vector product in blocks from the first row on (the dropped rows add exact zeros),
    with half the memory read for a triangular matrix. The last block keeps every row and the
    matrix's own layout, so the BLAS treats its last columns as in the full product.
    :meth:`GPPredictor.predict_one` checks the bits before it uses one.
    """

    BLOCK = 64

    def __init__(self, matrix: np.ndarray):
        m, p = matrix.shape
        nonzero = matrix != 0
        last_row = np.where(nonzero.any(axis=0), m - 1 - np.argmax(nonzero[::-1], axis=0), 0)
        B, self.blocks, read = self.BLOCK, [], 0
        for first in range(0, p, B):
            stop = min(p, first + B)
            if stop == p:
                rows, part = m, matrix[:, first:stop]
            else:
                rows = min(m, -(-(int(last_row[first:stop].max()) + 1) // B) * B)
                part = np.ascontiguousarray(matrix[:rows, first:stop])
            self.blocks.append((first, stop, rows, part))
            read += rows * (stop - first)
        self.p = p
        self.saving = 1.0 - read / matrix.size        # the share of the matrix not read

    def __call__(self, w: np.ndarray) -> np.ndarray:
        out = np.empty((1, self.p))
        for first, stop, rows, part in self.blocks:
            np.matmul(w[:, :rows], part, out=out[:, first:stop])
        return out


def exact_mean_predictor(inputs: np.ndarray, targets: np.ndarray, lengthscales: np.ndarray,
                         outputscale: float, noise_variance: float) -> GPPredictor:
    """An exact GP's posterior mean in closed form, eq. (7a): ``alpha = (K + sigma^2 I)^-1 g``.

    A mean-only predictor (empty variance arrays): what a simulated human with other
    hyperparameters needs (the sensitivity stage's scaled length scales). The GP stage exports
    the full predictor, variance included, from GPyTorch's own Cholesky factor.
    """
    from scipy.linalg import cho_factor, cho_solve

    x = np.asarray(inputs, dtype=np.float64)
    lengthscales = np.asarray(lengthscales, dtype=np.float64)
    # Differences scaled after subtracting (not ScaledPoints'): the bits of the predictors
    # the sensitivity stage has always computed.
    d = (x[:, None, :] - x[None, :, :]) / lengthscales
    k = se_kernel(np.sum(d * d, axis=-1), outputscale)
    k[np.diag_indices_from(k)] += noise_variance
    alpha = cho_solve(cho_factor(k, lower=True), np.asarray(targets, dtype=np.float64))
    empty = np.zeros((0, len(x)))
    return GPPredictor("exact", x, lengthscales, float(outputscale), float(noise_variance),
                       alpha, empty, empty)


# --- CasADi: the GP as the controller evaluates it -------------------------------------------

#: How the GP's spread enters the variance recursion: its variance (eq. 12b) or its standard
#: deviation (the published code).
GP_SPREADS = ("variance", "std")


def spread_of(variance: np.ndarray, spread: str) -> np.ndarray:
    """The GP spread the controller uses: ``variance`` itself, or its square root (``std``)."""
    return variance if spread == "variance" else np.sqrt(variance)


def gp_batch_function(predictor: GPPredictor, n_points: int, spread: str = "variance",
                      include_noise: bool = False):
    """The GP at ``n_points`` points in one CasADi evaluation: ``(v_hv, v_last) -> gp``.

    Inputs ``v_hv`` and ``v_last`` (``n_points`` each: the GP's two inputs, HV and last-AV
    velocity); output ``gp`` = ``[mean; spread]`` (``2 n_points``), the spread being the
    variance or the standard deviation (``spread``), with or without the noise variance. Same
    formulas as :meth:`GPPredictor.predict`, ``mean = k @ alpha`` and
    ``var = outputscale - |var_minus k|^2 + |var_plus k|^2``, the two variance terms folded into
    one quadratic form ``k^T (var_plus^T var_plus - var_minus^T var_minus) k``.

    One point is a scalar (SX) expression with the GP's arrays as constants, mapped serially
    over the points: compiled, that is one short loop body (about 650 operations for 20
    inducing points) that stays in the instruction cache, measured faster in the closed loop
    than both the matrix (MX) form and the fully unrolled points. Its size grows with the
    square of the number of GP points: meant for the sparse GP. :func:`check_gp_batch` compares
    it with :meth:`GPPredictor.predict`.
    """
    import casadi as ca

    if spread not in GP_SPREADS:
        raise ValueError(f"GP spread {spread!r}: expected one of {GP_SPREADS}")
    points = np.asarray(predictor.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"GP predictor points have shape {points.shape}, expected (m, 2) "
                         "(HV velocity, last-AV velocity)")
    inv_ls = 1.0 / np.asarray(predictor.lengthscales, dtype=np.float64)
    scaled_points = points * inv_ls
    sf2 = float(predictor.outputscale)
    quad = predictor.var_plus.T @ predictor.var_plus - predictor.var_minus.T @ predictor.var_minus

    x_hv, x_last = ca.SX.sym("v_hv"), ca.SX.sym("v_last")
    # kernels.se_kernel as a CasADi expression (symbolic: numpy cannot build it)
    k = ca.exp(-0.5 * ((x_hv * inv_ls[0] - ca.DM(scaled_points[:, 0])) ** 2
                       + (x_last * inv_ls[1] - ca.DM(scaled_points[:, 1])) ** 2))  # kernel / sf2
    mean = float(predictor.mean_offset) + ca.dot(k, ca.DM(sf2 * predictor.alpha))
    var = ca.fmax(sf2 + _symmetric_quadratic_form(sf2**2 * quad, k), 0.0)
    if include_noise:
        var = var + float(predictor.noise_variance)
    out = var if spread == "variance" else ca.sqrt(var)
    one_point = ca.Function("gp_point", [x_hv, x_last], [ca.vertcat(mean, out)])

    v_hv, v_last = ca.MX.sym("v_hv", n_points), ca.MX.sym("v_last", n_points)
    at_points = one_point.map(n_points, "serial")(v_hv.T, v_last.T)    # (2, n_points)
    return ca.Function("gp_batch", [v_hv, v_last],
                       [ca.vertcat(at_points[0, :].T, at_points[1, :].T)],
                       ["v_hv", "v_last"], ["gp"])


def _symmetric_quadratic_form(matrix: np.ndarray, k):
    """``k^T matrix k`` for a symmetric ``matrix``, from its upper triangle only:
    ``sum_i k_i (M_ii k_i + sum_{j>i} 2 M_ij k_j)``, about half the operations and constants
    of the dense product."""
    import casadi as ca

    n = matrix.shape[0]
    upper = [ca.dot(k[i:], ca.DM(np.concatenate([[matrix[i, i]], 2.0 * matrix[i, i + 1:]])))
             for i in range(n)]
    return ca.dot(k, ca.vertcat(*upper))


def check_gp_batch(function, predictor: GPPredictor, spread: str = "variance",
                   include_noise: bool = False, rtol: float = 1e-8) -> float:
    """Largest deviation of a :func:`gp_batch_function` from :meth:`GPPredictor.predict`;
    raises above ``rtol`` (relative to the output scale) on the GP's own points and a grid
    around them."""
    n_points = function.numel_in(0)
    points = np.asarray(predictor.points, dtype=np.float64)
    low, high = points.min(axis=0), points.max(axis=0)
    span = np.maximum(high - low, 1.0)
    grid = np.linspace(low - 0.2 * span, high + 0.2 * span, 40)
    probe = np.vstack([points, grid, grid[:, ::-1]])
    probe = np.vstack([probe, probe[: (-len(probe)) % n_points]])
    scale = max(float(predictor.outputscale), 1e-12)
    spread_scale = scale if spread == "variance" else np.sqrt(scale)
    worst = 0.0
    for block in probe.reshape(-1, n_points, 2):
        out = np.asarray(function(block[:, 0], block[:, 1])).ravel()
        mean, var = predictor.predict(block, include_noise=include_noise)
        dev = max(np.max(np.abs(out[:n_points] - mean)) / np.sqrt(scale),
                  np.max(np.abs(out[n_points:] - spread_of(var, spread))) / spread_scale)
        worst = max(worst, float(dev))
    if worst > rtol:
        raise ValueError(f"batched GP deviates from GPPredictor.predict by {worst:.2e} "
                         f"(relative to the output scale; tolerance {rtol:.0e})")
    return worst
