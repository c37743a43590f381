"""The simulated human driver (the plant's HV), shared by the closed loop and its studies.

A :class:`HumanModel` makes the :class:`Plant` of one run: the plant owns its state (its
velocity and the ARX's own history) and the random generator it is given, so a run is
reproducible from its seed and the loop knows nothing of how the human works. The closed loop
calls :meth:`Plant.advance` once per loop step with the last AV's velocity.

The deterministic human of the paper (REFERENCE.md section 2) is :class:`ArxGpHuman`: ARX plus
the exact GP's mean, with the ARX part on its own ARX history::

    v_arx[k+1] = -sum_i c_i v_arx[k+1-i] + sum_i b_i v_last[k+1-i]
    v_hv[k+1]  = max(v_hv_min, v_arx[k+1] + mu(v_hv[k], v_last[k]))

applied once per loop step whatever the ARX's own sample time. Before ``t = 0`` the HV and the
last AV are taken to have held their initial velocities.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from mixedplatoon.arx import ARX_ORDER, ArxModel


class Plant(Protocol):
    """The simulated HV of one run."""

    v_mps: float
    """The HV's velocity at the current step (m/s)."""

    def advance(self, v_last_mps: float) -> float:
        """One loop step: given the last AV's velocity at step k, the HV's velocity at k+1
        (which becomes :attr:`v_mps`)."""


class HumanModel(Protocol):
    """A simulated human driver: makes the plant of each run."""

    def start(self, v0_hv_mps: float, v0_last_mps: float, rng: np.random.Generator) -> Plant:
        """The plant of one run from the initial HV and last-AV velocities; random draws (if
        the human has any) come from ``rng`` only."""


@dataclasses.dataclass(frozen=True, eq=False)
class ArxGpHuman:
    """ARX plus a GP's posterior mean (``gp`` None: ARX alone), floored at ``v_min_mps``.

    Only the GP mean is needed (:meth:`~mixedplatoon.gp_predict.GPPredictor.mean_one`), so the
    plant does not pay for the exact GP's variance. Deterministic: the generator is not used.
    """

    arx: ArxModel
    gp: object | None
    v_min_mps: float | None

    def start(self, v0_hv_mps: float, v0_last_mps: float,
              rng: np.random.Generator | None = None) -> ArxGpPlant:
        return ArxGpPlant(self, *initial_state(v0_hv_mps, v0_last_mps))

    def gp_mean(self, v_hv_mps: float, v_last_mps: float) -> float:
        return 0.0 if self.gp is None else self.gp.mean_one(v_hv_mps, v_last_mps)


@dataclasses.dataclass(eq=False)
class ArxGpPlant:
    """The state of an :class:`ArxGpHuman` in one run: its velocity and the ARX's histories
    (its own ARX velocities and the last AV's velocities, most recent first)."""

    model: ArxGpHuman
    v_mps: float
    v_arx_hist_mps: np.ndarray
    v_last_hist_mps: np.ndarray

    def advance(self, v_last_mps: float) -> float:
        v_arx = arx_next(self.model.arx, self.v_arx_hist_mps, self.v_last_hist_mps, v_last_mps)
        v_hv = v_arx + self.model.gp_mean(self.v_mps, v_last_mps)
        self.v_mps = v_hv = floored(v_hv, self.model.v_min_mps)
        return v_hv


def initial_state(v0_hv_mps: float, v0_last_mps: float
                  ) -> tuple[float, np.ndarray, np.ndarray]:
    """A plant's state at t = 0: its velocity and the ARX's histories (own velocities, the last
    AV's), both vehicles having held their initial velocities before the start."""
    return (float(v0_hv_mps), np.full(ARX_ORDER, float(v0_hv_mps)),
            np.full(ARX_ORDER, float(v0_last_mps)))


def arx_next(arx: ArxModel, v_arx_hist_mps: np.ndarray, v_last_hist_mps: np.ndarray,
             v_last_mps: float) -> float:
    """One step of the ARX on its own history: the last AV's velocity ``v_last_mps`` enters
    ``v_last_hist_mps``, the new ARX velocity is returned and enters ``v_arx_hist_mps`` (both
    most recent first, updated in place). Every plant of this module steps its ARX here, so a
    stochastic human with its randomness switched off is the deterministic one to the bit."""
    v_last_hist_mps[1:] = v_last_hist_mps[:-1]
    v_last_hist_mps[0] = v_last_mps
    v_arx = float(-np.dot(arx.c, v_arx_hist_mps) + np.dot(arx.b, v_last_hist_mps))
    v_arx_hist_mps[1:] = v_arx_hist_mps[:-1]
    v_arx_hist_mps[0] = v_arx
    return v_arx


def floored(v_mps: float, v_min_mps: float | None) -> float:
    """``max(v_min_mps, v_mps)``, or ``v_mps`` without a floor."""
    return v_mps if v_min_mps is None else max(v_min_mps, v_mps)


# --- stochastic humans (the Monte Carlo's; :mod:`mixedplatoon.monte_carlo`) -------------------
#
# Each draws only from the generator its plant is started with, and draws the same numbers
# whatever the loop does (one per step, or one block per ``block_steps`` steps), so two
# controllers run with the same seed face the same human (common random numbers).


class GpMean:
    """The posterior mean of an exported GP of two inputs at one point, as
    :meth:`~mixedplatoon.gp_predict.GPPredictor.mean_one` computes it (the same operations in
    the same order, so the same bits), on arrays allocated once: about 3x faster for the exact
    GP's 862-2152 training points, which makes it the plant's largest cost per step."""

    def __init__(self, gp):
        if gp.input_dim != 2:
            raise ValueError(f"GpMean: a GP of {gp.input_dim} inputs, expected 2")
        inv = 1.0 / gp.lengthscales
        scaled = gp.points / gp.lengthscales
        self.inv0, self.inv1 = inv[0], inv[1]
        self.c0, self.c1 = np.ascontiguousarray(scaled[:, 0]), np.ascontiguousarray(scaled[:, 1])
        self.alpha = np.ascontiguousarray(gp.alpha)
        self.outputscale, self.mean_offset = gp.outputscale, gp.mean_offset
        self._b0, self._b1 = np.empty_like(self.c0), np.empty_like(self.c0)

    def __call__(self, x0: float, x1: float) -> float:
        b0, b1 = self._b0, self._b1
        np.subtract(x0 * self.inv0, self.c0, out=b0)
        np.multiply(b0, b0, out=b0)
        np.subtract(x1 * self.inv1, self.c1, out=b1)
        np.multiply(b1, b1, out=b1)
        np.add(b0, b1, out=b0)
        np.multiply(-0.5, b0, out=b0)
        np.exp(b0, out=b0)
        np.multiply(self.outputscale, b0, out=b0)
        return self.mean_offset + float(b0 @ self.alpha)


class PredictiveStdGrid:
    """A GP's predictive standard deviation tabulated once on a regular grid over the
    velocity box, interpolated bilinearly per query.

    The exact GP's variance needs a triangular solve over every training point (2152 in the
    reference variant, about 0.7 ms a point): too slow for a loop step. The table is made once
    (:meth:`tabulate`, in chunks, with the GP's own ``predict``), its spacing a fraction of each
    input's length scale, and its interpolation error is measured against the exact std on
    random points (:meth:`interpolation_error`). A query outside the box is answered exactly by
    ``gp`` (when given; counted in :attr:`exact_queries`).
    """

    def __init__(self, low: tuple[float, float], step: tuple[float, float], values: np.ndarray,
                 include_noise: bool, gp=None):
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or min(values.shape) < 2:
            raise ValueError(f"std grid: values of shape {values.shape}, expected (n0, n1) with "
                             "n0, n1 >= 2")
        self.low = (float(low[0]), float(low[1]))
        self.step = (float(step[0]), float(step[1]))
        self.values, self.include_noise, self.gp = values, bool(include_noise), gp
        self.n0, self.n1 = values.shape
        self._inv0, self._inv1 = 1.0 / self.step[0], 1.0 / self.step[1]
        self._flat = values.ravel().tolist()     # Python floats: cheaper to index one at a time
        self.exact_queries = 0

    @property
    def high(self) -> tuple[float, float]:
        return (self.low[0] + self.step[0] * (self.n0 - 1),
                self.low[1] + self.step[1] * (self.n1 - 1))

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        return (self.low[0] + self.step[0] * np.arange(self.n0),
                self.low[1] + self.step[1] * np.arange(self.n1))

    @classmethod
    def tabulate(cls, gp, v_min_mps: float, v_max_mps: float, points_per_lengthscale: float,
                 include_noise: bool, chunk: int = 1024) -> PredictiveStdGrid:
        """The table of ``gp``'s predictive std (latent, plus the noise variance when
        ``include_noise``) on ``[v_min, v_max]^2``, spacing ``lengthscale / points_per_lengthscale``
        per input (rounded so the grid ends at ``v_max``)."""
        if not v_max_mps > v_min_mps or not points_per_lengthscale > 0:
            raise ValueError(f"std grid: box [{v_min_mps}, {v_max_mps}] and "
                             f"{points_per_lengthscale} points per length scale; expected "
                             "v_max > v_min and a positive number of points")
        span = v_max_mps - v_min_mps
        counts = [int(np.ceil(span * points_per_lengthscale / ls)) + 1 for ls in gp.lengthscales]
        axes = [np.linspace(v_min_mps, v_max_mps, n) for n in counts]
        points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
        values = exact_std(gp, points, include_noise, chunk).reshape(counts)
        return cls((v_min_mps, v_min_mps), (span / (counts[0] - 1), span / (counts[1] - 1)),
                   values, include_noise, gp)

    def __call__(self, x0: float, x1: float) -> float:
        u = (x0 - self.low[0]) * self._inv0
        w = (x1 - self.low[1]) * self._inv1
        if not (0.0 <= u <= self.n0 - 1 and 0.0 <= w <= self.n1 - 1):
            return self._exact(x0, x1)
        i, j = min(int(u), self.n0 - 2), min(int(w), self.n1 - 2)
        fu, fw = u - i, w - j
        v, k = self._flat, i * self.n1 + j
        return ((1.0 - fu) * ((1.0 - fw) * v[k] + fw * v[k + 1])
                + fu * ((1.0 - fw) * v[k + self.n1] + fw * v[k + self.n1 + 1]))

    def _exact(self, x0: float, x1: float) -> float:
        if self.gp is None:
            raise ValueError(f"std grid: ({x0:.3f}, {x1:.3f}) m/s is outside the grid "
                             f"{self.low} .. {self.high} and no GP was given to answer it")
        self.exact_queries += 1
        return float(exact_std(self.gp, np.array([[x0, x1]]), self.include_noise)[0])

    def interpolation_error(self, gp, n_points: int, seed: int = 0) -> dict:
        """The table against ``gp``'s exact std on ``n_points`` uniform random points of the
        box: largest and 99th-percentile absolute error (m/s), largest relative error."""
        rng = np.random.default_rng(seed)
        low, high = np.array(self.low), np.array(self.high)
        points = low + (high - low) * rng.random((n_points, 2))
        exact = exact_std(gp, points, self.include_noise)
        table = np.array([self(a, b) for a, b in points])
        err = np.abs(table - exact)
        return {"points": int(n_points), "seed": int(seed), "max_abs_error_mps": float(err.max()),
                "p99_abs_error_mps": float(np.quantile(err, 0.99)),
                "max_rel_error": float(np.max(err / exact)),
                "std_min_mps": float(exact.min()), "std_max_mps": float(exact.max())}

    def to_npz(self, path) -> None:
        np.savez(path, low=np.array(self.low), step=np.array(self.step), values=self.values,
                 include_noise=np.array(self.include_noise))

    @classmethod
    def from_npz(cls, path, gp=None) -> PredictiveStdGrid:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("low", "step", "values", "include_noise") if k not in data]
            if missing:
                raise ValueError(f"{path}: std grid lacks arrays {missing}")
            return cls(tuple(data["low"]), tuple(data["step"]), data["values"],
                       bool(data["include_noise"]), gp)


def exact_std(gp, points: np.ndarray, include_noise: bool, chunk: int = 1024) -> np.ndarray:
    """``gp``'s predictive std at ``points`` (n, 2), by its own ``predict`` in chunks (the
    exact GP's variance holds an (n, m) kernel block per chunk)."""
    points = np.asarray(points, dtype=np.float64)
    out = np.empty(len(points))
    for start in range(0, len(points), chunk):
        _, var = gp.predict(points[start:start + chunk], include_noise=include_noise)
        out[start:start + chunk] = np.sqrt(var)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class GpSampleHuman:
    """ARX plus a draw from the GP's predictive distribution at every step::

        v_hv[k+1] = max(v_min, v_arx[k+1] + mu(v_hv[k], v_last[k]) + s(v_hv[k], v_last[k]) z[k])

    with ``z[k]`` standard normal from the run's generator (one per step), ``mu`` the exact
    GP's mean (:class:`GpMean`, the deterministic human's to the bit) and ``s`` its predictive
    std (a :class:`PredictiveStdGrid`, or any callable), times ``std_scale``. With ``s = 0`` it
    is :class:`ArxGpHuman`. Used both for the human the controller's GP describes
    (``gp_sample``) and for another driver's GP (``other_driver``).
    """

    arx: ArxModel
    gp: object
    std: object
    v_min_mps: float | None
    std_scale: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "_mean", GpMean(self.gp))

    def start(self, v0_hv_mps: float, v0_last_mps: float,
              rng: np.random.Generator) -> GpSamplePlant:
        return GpSamplePlant(self, rng, *initial_state(v0_hv_mps, v0_last_mps))


@dataclasses.dataclass(eq=False)
class GpSamplePlant:
    """The state of a :class:`GpSampleHuman` in one run."""

    model: GpSampleHuman
    rng: np.random.Generator
    v_mps: float
    v_arx_hist_mps: np.ndarray
    v_last_hist_mps: np.ndarray

    def advance(self, v_last_mps: float) -> float:
        m = self.model
        z = self.rng.standard_normal()
        v_arx = arx_next(m.arx, self.v_arx_hist_mps, self.v_last_hist_mps, v_last_mps)
        v_prev = self.v_mps
        v_hv = v_arx + m._mean(v_prev, v_last_mps)
        v_hv = v_hv + m.std_scale * m.std(v_prev, v_last_mps) * z
        self.v_mps = v_hv = floored(v_hv, m.v_min_mps)
        return v_hv


@dataclasses.dataclass(frozen=True, eq=False)
class ResidualReplayHuman:
    """ARX plus real residual sequences (``v_H[k] - ARX[k]`` of held-out logs, one per ARX
    step), replayed in blocks of ``block_steps`` consecutive samples::

        v_hv[k+1] = max(v_min, v_arx[k+1] + r[k+1])

    Each block starts at a uniformly drawn sample of the concatenated logs at which a whole
    block fits (a log with more such starts is drawn more often); a new block is drawn when
    one is used up. A human the model has not seen: no GP, its deviations are a driver's own.
    """

    arx: ArxModel
    residuals: tuple[np.ndarray, ...]
    block_steps: int
    v_min_mps: float | None

    def __post_init__(self):
        lengths = [len(r) for r in self.residuals]
        if self.block_steps < 1 or not lengths or self.block_steps > min(lengths):
            raise ValueError(f"residual replay: block_steps = {self.block_steps}; expected 1 .. "
                             f"{min(lengths, default=0)} (the shortest residual sequence)")
        starts = np.array([n - self.block_steps + 1 for n in lengths])
        object.__setattr__(self, "_offsets", np.concatenate([[0], np.cumsum(starts)]))
        object.__setattr__(self, "_lists", tuple(np.asarray(r, float).tolist()
                                                 for r in self.residuals))

    def draw_block(self, rng: np.random.Generator) -> tuple[int, int]:
        """(sequence index, first sample) of a new block."""
        u = int(rng.integers(self._offsets[-1]))
        log = int(np.searchsorted(self._offsets, u, side="right")) - 1
        return log, u - int(self._offsets[log])

    def start(self, v0_hv_mps: float, v0_last_mps: float,
              rng: np.random.Generator) -> ResidualReplayPlant:
        return ResidualReplayPlant(self, rng, *initial_state(v0_hv_mps, v0_last_mps))


@dataclasses.dataclass(eq=False)
class ResidualReplayPlant:
    """The state of a :class:`ResidualReplayHuman` in one run (the block in use)."""

    model: ResidualReplayHuman
    rng: np.random.Generator
    v_mps: float
    v_arx_hist_mps: np.ndarray
    v_last_hist_mps: np.ndarray
    block: list = dataclasses.field(default_factory=list)
    position: int = 0

    def advance(self, v_last_mps: float) -> float:
        m = self.model
        if self.position == len(self.block):
            log, first = m.draw_block(self.rng)
            self.block = m._lists[log][first:first + m.block_steps]
            self.position = 0
        r = self.block[self.position]
        self.position += 1
        v_arx = arx_next(m.arx, self.v_arx_hist_mps, self.v_last_hist_mps, v_last_mps)
        self.v_mps = v_hv = floored(v_arx + r, m.v_min_mps)
        return v_hv
