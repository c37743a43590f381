"""The field's car-following models (issue 23): the Intelligent Driver Model and Gipps' model.

Both give the follower's motion from its own velocity ``v_mps``, its leader's ``v_lead_mps``
and the net gap ``gap_m`` (bumper to bumper: the leader's position minus the follower's minus
the leader's length). The formulas are numpy and vectorised over any broadcastable shapes.

- IDM (Treiber, Hennecke and Helbing 2000): an acceleration,
  ``a = a_max [1 - (v / v0)^delta - (s*(v, dv) / s)^2]`` with the desired gap
  ``s* = s0 + max(0, v T + v dv / (2 sqrt(a_max b)))`` and ``dv = v - v_lead``.
- Gipps (1981): the velocity one reaction time ``tau`` later, the smaller of a free-road
  ``v + 2.5 a tau (1 - v / V) sqrt(0.025 + v / V)`` and a safe
  ``-b tau + sqrt(b^2 tau^2 + b (2 (s - s0) - v tau + v_lead^2 / b_hat))`` (``b``, ``b_hat``
  the follower's and its estimate of the leader's deceleration, both > 0 here; Gipps writes
  them negative), floored at 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class IdmParameters:
    """IDM parameters, SI units."""

    v0_mps: float               # desired speed
    time_headway_s: float       # T
    s0_m: float                 # jam distance (minimum net gap)
    a_max_mps2: float           # maximum acceleration
    b_comf_mps2: float          # comfortable deceleration (> 0)
    delta: float = 4.0          # acceleration exponent (4 in the original paper)


@dataclasses.dataclass(frozen=True)
class GippsParameters:
    """Gipps parameters, SI units; decelerations positive."""

    a_max_mps2: float           # maximum acceleration
    b_mps2: float               # the follower's most severe braking (> 0)
    b_lead_mps2: float          # its estimate of the leader's (> 0)
    v_desired_mps: float        # V
    s0_m: float                 # the margin kept at standstill (Gipps' s_{n-1} beyond length)


def idm_acceleration(v_mps, v_lead_mps, gap_m, p: IdmParameters) -> np.ndarray:
    """The IDM acceleration (m/s^2); a net gap <= 0 is refused (the model is singular there).

    Parameters
    ----------
    v_mps, v_lead_mps, gap_m : array-like
        follower's velocity, leader's velocity, net gap (m, > 0).
    p : IdmParameters
    """
    v, v_lead, gap = (np.asarray(x, dtype=float) for x in (v_mps, v_lead_mps, gap_m))
    if np.any(gap <= 0.0):
        raise ValueError(f"IDM: net gap {float(np.min(gap)):.3g} m <= 0 (a collision)")
    interaction = v * p.time_headway_s + v * (v - v_lead) / (2.0 * np.sqrt(p.a_max_mps2
                                                                         * p.b_comf_mps2))
    desired_gap = p.s0_m + np.maximum(0.0, interaction)
    free = np.power(np.maximum(v, 0.0) / p.v0_mps, p.delta)
    return p.a_max_mps2 * (1.0 - free - (desired_gap / gap) ** 2)


def gipps_velocity(v_mps, v_lead_mps, gap_m, p: GippsParameters, tau_s: float) -> np.ndarray:
    """The Gipps velocity (m/s) one reaction time ``tau_s`` later, floored at 0.

    Parameters
    ----------
    v_mps, v_lead_mps, gap_m : array-like
        follower's velocity, leader's velocity, net gap (m).
    p : GippsParameters
    tau_s
        the reaction time, which is also the model's update interval (s, > 0).
    """
    if tau_s <= 0.0:
        raise ValueError(f"Gipps: tau_s = {tau_s}: expected > 0")
    v, v_lead, gap = (np.asarray(x, dtype=float) for x in (v_mps, v_lead_mps, gap_m))
    ratio = np.maximum(v, 0.0) / p.v_desired_mps
    free = v + 2.5 * p.a_max_mps2 * tau_s * (1.0 - ratio) * np.sqrt(0.025 + ratio)
    b = p.b_mps2
    radicand = b**2 * tau_s**2 + b * (2.0 * (gap - p.s0_m) - v * tau_s
                                       + v_lead**2 / p.b_lead_mps2)
    safe = -b * tau_s + np.sqrt(np.maximum(radicand, 0.0))
    return np.maximum(0.0, np.minimum(free, safe))
