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
        return ArxGpPlant(self, float(v0_hv_mps), np.full(ARX_ORDER, float(v0_hv_mps)),
                          np.full(ARX_ORDER, float(v0_last_mps)))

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
        arx = self.model.arx
        self.v_last_hist_mps[1:] = self.v_last_hist_mps[:-1]
        self.v_last_hist_mps[0] = v_last_mps
        v_arx = float(-np.dot(arx.c, self.v_arx_hist_mps) + np.dot(arx.b, self.v_last_hist_mps))
        v_hv = v_arx + self.model.gp_mean(self.v_mps, v_last_mps)
        if self.model.v_min_mps is not None:
            v_hv = max(self.model.v_min_mps, v_hv)
        self.v_arx_hist_mps[1:] = self.v_arx_hist_mps[:-1]
        self.v_arx_hist_mps[0] = v_arx
        self.v_mps = v_hv
        return v_hv
