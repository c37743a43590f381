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

Simulation along a log (:func:`simulate_idm`, :func:`simulate_gipps`): the follower starts
from a given state and its leader's position and velocity are given on a uniform grid (one
column per lane: several logs, or several parameter sets, run side by side). Schemes:

- IDM, ballistic with step ``dt_s``: ``p += v dt + a dt^2 / 2``, ``v += a dt``, the
  acceleration held over the step; a step whose velocity would turn negative stops the follower
  where it reaches 0 (``p += v^2 / (2 |a|)``, ``v = 0``), so ``v >= 0``. The net gap handed to
  the formula is floored at ``min_gap_m`` (> 0; the formula is singular at 0), so a simulated
  collision shows as a large spacing error, not an exception.
- Gipps, its own update: the velocity one reaction time later, ``v[i+1] = gipps_velocity(...)``,
  the position by the trapezoid ``p += (v[i] + v[i+1]) tau / 2``; the grid step is ``tau``.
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


@dataclasses.dataclass(frozen=True)
class FollowerTrace:
    """A simulated follower on the simulation grid: ``p_m`` and ``v_mps`` of shape
    ``(n_steps + 1, lanes)``, row i at time ``i * dt_s`` after the start."""

    dt_s: float
    p_m: np.ndarray
    v_mps: np.ndarray


def _lanes(p_lead_m, v_lead_mps, p0_m, v0_mps):
    p_lead = np.atleast_2d(np.asarray(p_lead_m, dtype=float).T).T
    v_lead = np.atleast_2d(np.asarray(v_lead_mps, dtype=float).T).T
    if p_lead.shape != v_lead.shape:
        raise ValueError(f"leader positions {p_lead.shape} and velocities {v_lead.shape}: "
                         "expected the same shape (steps + 1, lanes)")
    lanes = p_lead.shape[1]
    p = np.broadcast_to(np.asarray(p0_m, dtype=float), (lanes,)).copy()
    v = np.broadcast_to(np.asarray(v0_mps, dtype=float), (lanes,)).copy()
    return p_lead, v_lead, p, v


def simulate_idm(p_lead_m, v_lead_mps, p0_m, v0_mps, p: IdmParameters, dt_s: float,
                 length_m: float, min_gap_m: float = 0.01) -> FollowerTrace:
    """The IDM follower along a leader, ballistic (module docstring).

    The step is :func:`idm_acceleration`'s formula with the same floating-point operations in
    the same order (so the same numbers), its per-lane constants computed once and every
    intermediate in a preallocated buffer: the loop's cost is numpy's per-call overhead, not
    the lanes (``tests/test_car_following.py`` checks the trace against the formula's).

    Parameters
    ----------
    p_lead_m, v_lead_mps : array-like, shape (n_steps + 1,) or (n_steps + 1, lanes)
        the leader's position (m) and velocity (m/s) at the grid times ``i * dt_s``.
    p0_m, v0_mps : float or array-like (lanes,)
        the follower's position (m, same reference point as the leader's) and velocity at 0.
    p : IdmParameters
        fields may be arrays of shape (lanes,) (one parameter set per lane).
    dt_s : float
        grid step (s, > 0).
    length_m : float
        the leader's length: net gap = leader's position - follower's - ``length_m``.
    min_gap_m : float
        floor of the net gap handed to the formula (m, > 0; so the formula's refusal of a
        net gap <= 0 cannot trigger here).
    """
    if dt_s <= 0.0 or min_gap_m <= 0.0:
        raise ValueError(f"simulate_idm: dt_s = {dt_s}, min_gap_m = {min_gap_m}: expected > 0")
    p_lead, v_lead, pos, vel = _lanes(p_lead_m, v_lead_mps, p0_m, v0_mps)
    out_p, out_v = np.empty_like(p_lead), np.empty_like(p_lead)
    out_p[0], out_v[0] = pos, vel
    a_max, headway, s0, v0 = p.a_max_mps2, p.time_headway_s, p.s0_m, p.v0_mps
    two_sqrt_ab = 2.0 * np.sqrt(p.a_max_mps2 * p.b_comf_mps2)
    dt2 = dt_s**2
    gap, term, desired, acc, new_v, moved = (np.empty_like(pos) for _ in range(6))
    stops = np.empty(pos.shape, dtype=bool)
    for i in range(len(p_lead) - 1):
        # gap = max(p_lead - pos - length, min_gap)
        np.subtract(p_lead[i], pos, out=gap)
        np.subtract(gap, length_m, out=gap)
        np.maximum(gap, min_gap_m, out=gap)
        # desired = s0 + max(0, v T + v (v - v_lead) / (2 sqrt(a b)))
        np.subtract(vel, v_lead[i], out=term)
        np.multiply(vel, term, out=term)
        np.divide(term, two_sqrt_ab, out=term)
        np.multiply(vel, headway, out=desired)
        np.add(desired, term, out=desired)
        np.maximum(0.0, desired, out=desired)
        np.add(s0, desired, out=desired)
        # acc = a (1 - (max(v, 0) / v0)^delta - (desired / gap)^2)
        np.maximum(vel, 0.0, out=acc)
        np.divide(acc, v0, out=acc)
        np.power(acc, p.delta, out=acc)
        np.subtract(1.0, acc, out=acc)
        np.divide(desired, gap, out=term)
        np.multiply(term, term, out=term)
        np.subtract(acc, term, out=acc)
        np.multiply(a_max, acc, out=acc)
        # ballistic step; a step reaching v < 0 stops where v = 0
        np.multiply(acc, dt_s, out=new_v)
        np.add(vel, new_v, out=new_v)
        np.multiply(vel, dt_s, out=moved)
        np.multiply(0.5, acc, out=term)
        np.multiply(term, dt2, out=term)
        np.add(moved, term, out=moved)
        np.less(new_v, 0.0, out=stops)
        if stops.any():
            braking = np.where(stops, -acc, 1.0)
            moved = np.where(stops, vel**2 / (2.0 * braking), moved)
        np.add(pos, moved, out=pos)
        np.maximum(new_v, 0.0, out=vel)
        out_p[i + 1], out_v[i + 1] = pos, vel
    return FollowerTrace(float(dt_s), out_p, out_v)


def simulate_gipps(p_lead_m, v_lead_mps, p0_m, v0_mps, p: GippsParameters, tau_s: float,
                   length_m: float) -> FollowerTrace:
    """The Gipps follower along a leader given at the grid times ``i * tau_s`` (module
    docstring); arguments as :func:`simulate_idm`'s, the grid step being the reaction time."""
    p_lead, v_lead, pos, vel = _lanes(p_lead_m, v_lead_mps, p0_m, v0_mps)
    out_p, out_v = np.empty_like(p_lead), np.empty_like(p_lead)
    out_p[0], out_v[0] = pos, vel
    for i in range(len(p_lead) - 1):
        new_v = gipps_velocity(vel, v_lead[i], p_lead[i] - pos - length_m, p, tau_s)
        pos = pos + 0.5 * (vel + new_v) * tau_s
        vel = new_v
        out_p[i + 1], out_v[i + 1] = pos, vel
    return FollowerTrace(float(tau_s), out_p, out_v)
