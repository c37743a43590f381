"""This project's own IDM plant (issue 23): a human that is not SUMO's, for the cross-check.

:class:`IdmHuman` is a :class:`~mixedplatoon.sim.human.HumanModel` built on
:func:`mixedplatoon.models.car_following.idm_acceleration`: per loop step, with the HV velocity
``v[k]``, the last AV's ``v_last[k]`` and the net gap ``s[k]`` (the loop's gap minus
``leader_length_m``)::

    a[k]   = idm_acceleration(v[k], v_last[k], s[k])
    v[k+1] = max(0, v[k] + dt a[k])

one IDM update per step, as SUMO's IDM takes it with ``stepping`` = the step. In the closed loop
the loop integrates the HV's position (eq. 9); :func:`follow_ballistic` runs the plant behind a
given trajectory of the last AV with SUMO's ballistic scheme (``--step-method.ballistic``)::

    x[k+1] = x[k] + dt (v[k] + v[k+1]) / 2

also in a step that ends at standstill (SUMO takes the step's acceleration as
``(v[k+1] - v[k]) / dt``, so its stop distance ``v[k]^2 / (2 |a|)`` is the same; measured).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mixedplatoon.models.car_following import IdmParameters, idm_acceleration
from mixedplatoon.sim.human import OneLane


@dataclasses.dataclass(frozen=True)
class IdmHuman:
    """The IDM as a plant: parameters ``p``, step ``dt_s`` (s), the leader's length taken off
    the loop's gap (m). Deterministic: the generator is not used."""

    p: IdmParameters
    dt_s: float
    leader_length_m: float = 0.0

    def start(self, v0_hv_mps: float, v0_last_mps: float, rng=None) -> OneLane:
        return OneLane(self.start_lanes(v0_hv_mps, v0_last_mps, [rng]))

    def start_lanes(self, v0_hv_mps: float, v0_last_mps: float, rngs: list) -> IdmLanes:
        return IdmLanes(self, len(rngs), v0_hv_mps)


class IdmLanes:
    """The lanes of an :class:`IdmHuman`: the HVs' velocities and last accelerations."""

    def __init__(self, model: IdmHuman, n: int, v0_hv_mps: float):
        self.model = model
        self.v_mps = np.full(n, float(v0_hv_mps))
        self.a_mps2 = np.zeros(n)

    def advance(self, v_last_mps: np.ndarray, gap_m: np.ndarray, out: np.ndarray) -> None:
        m = self.model
        self.a_mps2[:] = idm_acceleration(self.v_mps, v_last_mps, gap_m - m.leader_length_m, m.p)
        np.maximum(self.v_mps + m.dt_s * self.a_mps2, 0.0, out=out)
        self.v_mps[:] = out


def follow_ballistic(human: IdmHuman, p_av_m: np.ndarray, v_av_mps: np.ndarray,
                     p0_hv_m: float, v0_hv_mps: float) -> tuple[np.ndarray, np.ndarray]:
    """The plant behind a given trajectory of the last AV (samples 0..K), its positions by the
    ballistic scheme: the HV's positions and velocities at 0..K."""
    p_av, v_av = np.asarray(p_av_m, float), np.asarray(v_av_mps, float)
    lanes = human.start_lanes(v0_hv_mps, float(v_av[0]), [None])
    dt, out = human.dt_s, np.empty(1)
    p_hv, v_hv = np.empty(len(p_av)), np.empty(len(p_av))
    p_hv[0], v_hv[0] = p0_hv_m, v0_hv_mps
    for k in range(len(p_av) - 1):
        lanes.advance(v_av[k:k + 1], p_av[k:k + 1] - p_hv[k], out)
        v_hv[k + 1] = out[0]
        p_hv[k + 1] = p_hv[k] + dt * (v_hv[k] + v_hv[k + 1]) / 2.0
    return p_hv, v_hv
