"""The platoon of a closed-loop scenario: AVs led by a reference, the HV behind the last AV.

A scenario is one entry of the config's ``scenarios`` (:meth:`Scenario.from_config`). Index 0 is
the lead AV; the HV follows AV ``n_av``. The AVs are double integrators, eq. (9); the HV is a
:class:`mixedplatoon.sim.human.HumanModel`. The lead's reference is either steps (``reference_mps``,
each value held from its time on) or a pinned speed profile (``reference_profile``, read by
:func:`mixedplatoon.data.profiles.read_profile`, linear between its samples).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from collections.abc import Mapping

import numpy as np

from mixedplatoon.data.profiles import read_profile


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A closed-loop scenario (config ``scenarios.<name>``); index 0 is the lead AV."""

    name: str
    n_av: int
    duration_s: float
    reference_times_s: tuple[float, ...]
    reference_mps: tuple[float, ...]
    p0_av_m: tuple[float, ...]
    p0_hv_m: float
    v0_av_mps: tuple[float, ...]
    v0_hv_mps: float
    #: between the reference's samples: ``step`` (each value holds from its time on; the
    #: ``reference_mps`` form) or ``linear`` (a ``reference_profile``)
    reference_interpolation: str = "step"

    @functools.cached_property
    def _reference_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.reference_times_s), np.asarray(self.reference_mps)

    def reference(self, t_s: np.ndarray) -> np.ndarray:
        """The lead's reference (m/s) at times ``t_s`` (s). ``step``: each value holds from
        its time on; ``linear``: linear between the samples, the last value after the last."""
        times, values = self._reference_arrays
        if self.reference_interpolation == "linear":
            return np.interp(np.asarray(t_s, dtype=float), times, values)
        idx = np.searchsorted(times, np.asarray(t_s) + 1e-9) - 1
        return values[np.clip(idx, 0, None)]

    @classmethod
    def from_config(cls, name: str, entry: Mapping[str, object]) -> Scenario:
        """Parse one ``scenarios`` entry; errors name the scenario and key.

        Keys: ``n_av``, ``duration_s``, the reference as exactly one of ``reference_mps``
        (list of ``[t_s, v]``, first at 0: steps) and ``reference_profile`` (``file``,
        ``sha256``, ``units``: a pinned speed profile covering ``duration_s``, linear between
        its samples), either ``initial_positions_m`` (n_av + 1 values, AVs then HV) or
        ``initial_gaps_m`` (one value or n_av values: AV-AV gaps then the HV gap; lead AV at
        0), and ``initial_velocities_mps`` (one value or n_av + 1 values).
        """
        where = f"scenario {name!r}"
        if ("reference_mps" in entry) == ("reference_profile" in entry):
            raise ValueError(f"{where}: give exactly one of reference_mps (steps) and "
                             "reference_profile (a pinned speed profile)")
        try:
            n_av = int(entry["n_av"])
            duration_s = float(entry["duration_s"])
            steps = [(float(t), float(v)) for t, v in entry.get("reference_mps", [])]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{where}: expected n_av, duration_s and reference_mps as a list of "
                             f"[t_s, v_mps] pairs ({err!r})") from None
        if n_av < 1:
            raise ValueError(f"{where}: n_av = {n_av}, expected at least 1")
        interpolation = "step"
        if "reference_profile" in entry:
            profile = read_profile(entry["reference_profile"], where)
            if duration_s > profile.times_s[-1]:
                raise ValueError(f"{where}: duration_s = {duration_s:g} s is longer than its "
                                 f"reference_profile {profile.path} ({profile.times_s[-1]:g} s)")
            steps = list(zip(profile.times_s.tolist(), profile.speeds_mps.tolist(), strict=True))
            interpolation = "linear"
        increasing = all(a[0] < b[0] for a, b in itertools.pairwise(steps))
        if not steps or steps[0][0] != 0.0 or not increasing:
            raise ValueError(f"{where}: reference_mps times must start at 0 and increase")
        if ("initial_positions_m" in entry) == ("initial_gaps_m" in entry):
            raise ValueError(f"{where}: give exactly one of initial_positions_m, initial_gaps_m")
        if "initial_positions_m" in entry:
            positions = [float(p) for p in entry["initial_positions_m"]]
            if len(positions) != n_av + 1:
                raise ValueError(f"{where}: initial_positions_m has {len(positions)} values, "
                                 f"expected n_av + 1 = {n_av + 1} (AVs, then the HV)")
        else:
            gaps = np.broadcast_to(np.asarray(entry["initial_gaps_m"], float), (n_av,)) \
                if np.ndim(entry["initial_gaps_m"]) == 0 else np.asarray(entry["initial_gaps_m"],
                                                                        float)
            if gaps.shape != (n_av,):
                raise ValueError(f"{where}: initial_gaps_m has {gaps.size} values, expected one "
                                 f"or n_av = {n_av}")
            positions = list(-np.concatenate([[0.0], np.cumsum(gaps)]))
        v0 = entry.get("initial_velocities_mps", 0.0)
        velocities = [float(v0)] * (n_av + 1) if np.ndim(v0) == 0 else [float(v) for v in v0]
        if len(velocities) != n_av + 1:
            raise ValueError(f"{where}: initial_velocities_mps has {len(velocities)} values, "
                             f"expected one or n_av + 1 = {n_av + 1}")
        return cls(name, n_av, duration_s, tuple(t for t, _ in steps), tuple(v for _, v in steps),
                   tuple(positions[:-1]), positions[-1], tuple(velocities[:-1]), velocities[-1],
                   interpolation)

