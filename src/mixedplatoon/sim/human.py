"""The simulated human driver (the plant's HV), shared by the closed loop and its studies.

A :class:`HumanModel` makes the :class:`Plant` of one run: the plant owns its state (its
velocity and the ARX's own history) and the random generator it is given, so a run is
reproducible from its seed and the loop knows nothing of how the human works. The closed loop
calls :meth:`Plant.advance` once per loop step with the last AV's velocity and the HV gap (the
last AV's position minus the HV's) at that step: the humans of this module use the velocity
only, a car-following human (:mod:`mixedplatoon.sim.idm_human`, :mod:`mixedplatoon.sim.sumo_human`)
both. The Monte Carlo
steps many runs together: :func:`start_lanes` makes their plants as one :class:`PlantLanes`
(the humans of this module vectorise their lanes; any other human gets one plant per lane).
Every plant of this module is its human's lanes, a single run being one lane
(:class:`OneLane`), so a run's HV is the same to the bit however many run beside it.

The deterministic human of the paper (REFERENCE.md section 2) is :class:`ArxGpHuman`: ARX plus
the exact GP's mean, with the ARX part on its own ARX history::

    v_arx[k+1] = -sum_i c_i v_arx[k+1-i] + sum_i b_i v_last[k+1-i]
    v_hv[k+1]  = max(v_hv_min, v_arx[k+1] + mu(v_hv[k], v_last[k]))

applied once per loop step whatever the ARX's own sample time. Before ``t = 0`` the HV and the
last AV are taken to have held their initial velocities.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Protocol

import numpy as np

from mixedplatoon.core.artifacts import open_npz
from mixedplatoon.core.kernels import ScaledPoints, se_kernel
from mixedplatoon.models.arx import ARX_ORDER, ArxModel


class Plant(Protocol):
    """The simulated HV of one run."""

    v_mps: float
    """The HV's velocity at the current step (m/s)."""

    def advance(self, v_last_mps: float, gap_m: float) -> float:
        """One loop step: given the last AV's velocity and the HV gap (m) at step k, the HV's
        velocity at k+1 (which becomes :attr:`v_mps`)."""


class PlantLanes(Protocol):
    """The simulated HVs of ``n`` independent runs stepped together (lanes)."""

    v_mps: np.ndarray
    """The HVs' velocities at the current step (m/s), one per lane."""

    def advance(self, v_last_mps: np.ndarray, gap_m: np.ndarray, out: np.ndarray) -> None:
        """One loop step of every lane: given the last AVs' velocities and the HV gaps (m) at
        step k (one per lane), write the HVs' velocities at k+1 into ``out`` (they become
        :attr:`v_mps`)."""


class HumanModel(Protocol):
    """A simulated human driver: makes the plant of each run."""

    def start(self, v0_hv_mps: float, v0_last_mps: float, rng: np.random.Generator) -> Plant:
        """The plant of one run from the initial HV and last-AV velocities; random draws (if
        the human has any) come from ``rng`` only."""


def start_lanes(human: HumanModel, v0_hv_mps: float, v0_last_mps: float,
                rngs: list[np.random.Generator]) -> PlantLanes:
    """The plants of ``len(rngs)`` runs as lanes, lane i drawing from ``rngs[i]`` only: the
    human's own (``human.start_lanes``) where it has them, else :meth:`HumanModel.start`'s
    plants advanced in turn (:class:`EachPlant`)."""
    own = getattr(human, "start_lanes", None)
    if own is not None:
        return own(v0_hv_mps, v0_last_mps, rngs)
    return EachPlant([human.start(v0_hv_mps, v0_last_mps, rng) for rng in rngs])


class EachPlant:
    """:class:`PlantLanes` of any human: one :class:`Plant` per lane, advanced in turn."""

    def __init__(self, plants: list[Plant]):
        self.plants = plants

    @property
    def v_mps(self) -> np.ndarray:
        return np.array([plant.v_mps for plant in self.plants], dtype=np.float64)

    def advance(self, v_last_mps: np.ndarray, gap_m: np.ndarray, out: np.ndarray) -> None:
        for lane, (plant, v_last, gap) in enumerate(zip(self.plants, v_last_mps.tolist(),
                                                         gap_m.tolist())):
            out[lane] = plant.advance(v_last, gap)


class OneLane:
    """The :class:`Plant` of one run: a single lane of its human's :class:`PlantLanes`."""

    def __init__(self, lanes: PlantLanes):
        self.lanes = lanes
        self._v_last, self._gap, self._out = np.zeros(1), np.zeros(1), np.zeros(1)

    @property
    def v_mps(self) -> float:
        return float(self.lanes.v_mps[0])

    def advance(self, v_last_mps: float, gap_m: float) -> float:
        self._v_last[0], self._gap[0] = v_last_mps, gap_m
        self.lanes.advance(self._v_last, self._gap, self._out)
        return float(self._out[0])


def row_dots(rows: np.ndarray, vector: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``rows[i] @ vector`` into ``out[i]``, each the one BLAS dot that ``np.dot`` of two vectors
    makes (``np.vecdot`` makes it row by row in one call; a matrix-vector product would sum in
    another order, and so give other bits)."""
    if hasattr(np, "vecdot"):                          # numpy >= 2
        return np.vecdot(rows, vector, out=out)
    for i, row in enumerate(rows):
        out[i] = row @ vector
    return out


class ArxLanes:
    """What every plant of this module keeps, for ``n`` lanes: the HVs' velocities and the
    ARX's own histories (its velocities and the last AV's, most recent first, one row per
    lane), both vehicles having held their initial velocities before t = 0; and the ARX step
    on them (:meth:`arx_step`), the one every plant of this module takes, so a stochastic human
    with its randomness switched off is the deterministic one to the bit."""

    def __init__(self, arx: ArxModel, n: int, v0_hv_mps: float, v0_last_mps: float):
        self.c, self.b = np.array(arx.c, dtype=np.float64), np.array(arx.b, dtype=np.float64)
        self.v_mps = np.full(n, float(v0_hv_mps))
        self.v_arx_hist_mps = np.full((n, ARX_ORDER), float(v0_hv_mps))
        self.v_last_hist_mps = np.full((n, ARX_ORDER), float(v0_last_mps))
        self._v_arx, self._own, self._input = np.empty(n), np.empty(n), np.empty(n)

    def arx_step(self, v_last_mps: np.ndarray) -> np.ndarray:
        """One ARX step of every lane: the last AVs' velocities enter their histories; the new
        ARX velocities (an array the next step overwrites) enter theirs."""
        hist, last, v_arx = self.v_arx_hist_mps, self.v_last_hist_mps, self._v_arx
        last[:, 1:] = last[:, :-1]
        last[:, 0] = v_last_mps
        own = np.negative(row_dots(hist, self.c, self._own), out=self._own)
        np.add(own, row_dots(last, self.b, self._input), out=v_arx)   # -c.h + b.u
        hist[:, 1:] = hist[:, :-1]
        hist[:, 0] = v_arx
        return v_arx

    def floor(self, v_hv_mps: np.ndarray, v_min_mps: float | None) -> None:
        """``v_hv_mps`` floored at ``v_min_mps`` in place (``max(v_min, v)`` lane by lane, a
        NaN floored too), then the lanes' new velocities."""
        if v_min_mps is not None:
            np.copyto(v_hv_mps, v_min_mps, where=~(v_hv_mps > v_min_mps))
        self.v_mps[:] = v_hv_mps


@dataclasses.dataclass(frozen=True, eq=False)
class ArxGpHuman:
    """ARX plus a GP's posterior mean (``gp`` None: ARX alone), floored at ``v_min_mps``.

    Only the GP mean is needed (:meth:`~mixedplatoon.models.gp_predict.GPPredictor.mean_one`), so
    the plant does not pay for the exact GP's variance. Deterministic: the generator is not used.
    """

    arx: ArxModel
    gp: object | None
    v_min_mps: float | None

    def start(self, v0_hv_mps: float, v0_last_mps: float,
              rng: np.random.Generator | None = None) -> OneLane:
        return OneLane(self.start_lanes(v0_hv_mps, v0_last_mps, [rng]))

    def start_lanes(self, v0_hv_mps: float, v0_last_mps: float,
                    rngs: list) -> ArxGpLanes:
        return ArxGpLanes(self, len(rngs), v0_hv_mps, v0_last_mps)

    def gp_mean(self, v_hv_mps: float, v_last_mps: float) -> float:
        return 0.0 if self.gp is None else self.gp.mean_one(v_hv_mps, v_last_mps)


class ArxGpLanes(ArxLanes):
    """The lanes of an :class:`ArxGpHuman`."""

    def __init__(self, model: ArxGpHuman, n: int, v0_hv_mps: float, v0_last_mps: float):
        super().__init__(model.arx, n, v0_hv_mps, v0_last_mps)
        self.model, self._mean = model, np.empty(n)

    def advance(self, v_last_mps: np.ndarray, gap_m: np.ndarray, out: np.ndarray) -> None:
        v_arx = self.arx_step(v_last_mps)
        for lane, (v, v_last) in enumerate(zip(self.v_mps.tolist(), v_last_mps.tolist())):
            self._mean[lane] = self.model.gp_mean(v, v_last)
        np.add(v_arx, self._mean, out=out)
        self.floor(out, self.model.v_min_mps)


# --- stochastic humans (the Monte Carlo's; :mod:`mixedplatoon.studies.monte_carlo`)
# -------------------
#
# Each draws only from the generator its plant is started with, and draws the same numbers
# whatever the loop does (one per step, or one block per ``block_steps`` steps), so two
# controllers run with the same seed face the same human (common random numbers).


class GpMean:
    """The posterior mean of an exported GP of two inputs, as
    :meth:`~mixedplatoon.models.gp_predict.GPPredictor.mean_one` computes it (the same operations in
    the same order, so the same bits), at one point per lane (:meth:`at`): about 3x faster
    than ``mean_one`` for the exact GP's 862-2152 training points, which makes it the plant's
    largest cost per step. The points go through in chunks of about :attr:`CHUNK_ELEMENTS`
    kernel values, on arrays allocated once, so a chunk's arrays stay in the core's cache."""

    CHUNK_ELEMENTS = 8192

    def __init__(self, gp):
        if gp.input_dim != 2:
            raise ValueError(f"GpMean: a GP of {gp.input_dim} inputs, expected 2")
        points = ScaledPoints(gp.points, gp.lengthscales)
        inv, scaled = points.inv_lengthscales, points.scaled
        self.inv0, self.inv1 = inv[0], inv[1]
        self.c0, self.c1 = np.ascontiguousarray(scaled[:, 0]), np.ascontiguousarray(scaled[:, 1])
        self.alpha = np.ascontiguousarray(gp.alpha)
        self.outputscale, self.mean_offset = gp.outputscale, gp.mean_offset
        self.chunk = max(1, self.CHUNK_ELEMENTS // len(self.c0))
        shape = (self.chunk, len(self.c0))
        self._b0, self._b1 = np.empty(shape), np.empty(shape)
        self._out: dict[int, np.ndarray] = {}

    def __call__(self, x0: float, x1: float) -> float:
        return float(self.at(np.array([x0], dtype=np.float64),
                             np.array([x1], dtype=np.float64))[0])

    def at(self, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
        """The mean at the points ``(x0[i], x1[i])``: an array of ``len(x0)`` values that the
        next call with as many points overwrites."""
        n = len(x0)
        out = self._out.setdefault(n, np.empty(n))
        s0, s1 = np.multiply(x0, self.inv0), np.multiply(x1, self.inv1)
        for first in range(0, n, self.chunk):
            part = slice(first, min(n, first + self.chunk))
            b0, b1 = self._b0[:part.stop - first], self._b1[:part.stop - first]
            np.subtract(s0[part, None], self.c0, out=b0)
            np.multiply(b0, b0, out=b0)
            np.subtract(s1[part, None], self.c1, out=b1)
            np.multiply(b1, b1, out=b1)
            np.add(b0, b1, out=b0)
            se_kernel(b0, self.outputscale, out=b0)
            row_dots(b0, self.alpha, out[part])   # one BLAS dot per point, as mean_one's
        out += self.mean_offset
        return out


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
        _, var = self.gp.predict_one(np.array([x0, x1]), self.include_noise)   # = exact_std's
        return math.sqrt(var)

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
        with open_npz(path, "predictive std grid (.npz)", "prepare_safety_human",
                      ("low", "step", "values", "include_noise")) as data:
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

    @functools.cached_property
    def mean(self) -> GpMean:
        """The GP's mean, evaluated as the deterministic human's (built on first use)."""
        return GpMean(self.gp)

    def start(self, v0_hv_mps: float, v0_last_mps: float,
              rng: np.random.Generator) -> OneLane:
        return OneLane(self.start_lanes(v0_hv_mps, v0_last_mps, [rng]))

    def start_lanes(self, v0_hv_mps: float, v0_last_mps: float,
                    rngs: list[np.random.Generator]) -> GpSampleLanes:
        return GpSampleLanes(self, rngs, v0_hv_mps, v0_last_mps)


class GpSampleLanes(ArxLanes):
    """The lanes of a :class:`GpSampleHuman`, lane i drawing from ``rngs[i]``."""

    def __init__(self, model: GpSampleHuman, rngs: list[np.random.Generator],
                 v0_hv_mps: float, v0_last_mps: float):
        super().__init__(model.arx, len(rngs), v0_hv_mps, v0_last_mps)
        self.model, self.rngs = model, rngs
        self._z, self._std = np.empty(len(rngs)), np.empty(len(rngs))

    def advance(self, v_last_mps: np.ndarray, gap_m: np.ndarray, out: np.ndarray) -> None:
        m, z, std = self.model, self._z, self._std
        for lane, rng in enumerate(self.rngs):
            z[lane] = rng.standard_normal()
        v_arx = self.arx_step(v_last_mps)
        v_prev = self.v_mps
        np.add(v_arx, m.mean.at(v_prev, v_last_mps), out=out)
        for lane, (v, v_last) in enumerate(zip(v_prev.tolist(), v_last_mps.tolist())):
            std[lane] = m.std(v, v_last)          # a table look-up: cheaper point by point
        np.multiply(m.std_scale, std, out=std)
        np.multiply(std, z, out=std)
        np.add(out, std, out=out)                 # v + (std_scale * s) * z
        self.floor(out, m.v_min_mps)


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

    @functools.cached_property
    def block_offsets(self) -> np.ndarray:
        """Where each sequence's block starts begin in the concatenation of all of them."""
        starts = np.array([len(r) - self.block_steps + 1 for r in self.residuals])
        return np.concatenate([[0], np.cumsum(starts)])

    @functools.cached_property
    def residual_lists(self) -> tuple[list[float], ...]:
        """The residual sequences as lists (a lane reads them sample by sample)."""
        return tuple(np.asarray(r, float).tolist() for r in self.residuals)

    def draw_block(self, rng: np.random.Generator) -> tuple[int, int]:
        """(sequence index, first sample) of a new block."""
        offsets = self.block_offsets
        u = int(rng.integers(offsets[-1]))
        log = int(np.searchsorted(offsets, u, side="right")) - 1
        return log, u - int(offsets[log])

    def start(self, v0_hv_mps: float, v0_last_mps: float,
              rng: np.random.Generator) -> OneLane:
        return OneLane(self.start_lanes(v0_hv_mps, v0_last_mps, [rng]))

    def start_lanes(self, v0_hv_mps: float, v0_last_mps: float,
                    rngs: list[np.random.Generator]) -> ResidualReplayLanes:
        return ResidualReplayLanes(self, rngs, v0_hv_mps, v0_last_mps)


class ResidualReplayLanes(ArxLanes):
    """The lanes of a :class:`ResidualReplayHuman`, lane i drawing its blocks from
    ``rngs[i]``: each lane's block in use and its position in it."""

    def __init__(self, model: ResidualReplayHuman, rngs: list[np.random.Generator],
                 v0_hv_mps: float, v0_last_mps: float):
        super().__init__(model.arx, len(rngs), v0_hv_mps, v0_last_mps)
        self.model, self.rngs = model, rngs
        self.blocks: list[list[float]] = [[] for _ in rngs]
        self.positions = [0] * len(rngs)
        self._residual = np.empty(len(rngs))

    def advance(self, v_last_mps: np.ndarray, gap_m: np.ndarray, out: np.ndarray) -> None:
        m, blocks, positions = self.model, self.blocks, self.positions
        for lane, rng in enumerate(self.rngs):
            if positions[lane] == len(blocks[lane]):
                log, first = m.draw_block(rng)
                blocks[lane] = m.residual_lists[log][first:first + m.block_steps]
                positions[lane] = 0
            self._residual[lane] = blocks[lane][positions[lane]]
            positions[lane] += 1
        np.add(self.arx_step(v_last_mps), self._residual, out=out)
        self.floor(out, m.v_min_mps)
