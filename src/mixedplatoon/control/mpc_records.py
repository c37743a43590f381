"""What one controller step takes and gives: the measurement, the GP terms, the plan and its
status (the records of :mod:`mixedplatoon.control.mpc`, which re-exports them)."""

from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import numpy as np


class StepStatus(enum.StrEnum):
    """What a controller step applied (the traces' ``status`` column holds the values)."""

    OK = "ok"
    SLACK = "slack"
    FALLBACK_SHIFT = "fallback_shift"
    FALLBACK_BRAKE = "fallback_brake"

    @property
    def meaning(self) -> str:
        return STEP_MEANINGS[self]


STEP_MEANINGS = {
    StepStatus.OK: "a verified solution, every gap constraint met",
    StepStatus.SLACK: "a verified solution that needed slack: some planned gap falls short",
    StepStatus.FALLBACK_SHIFT: "the solve failed: the previous plan, shifted by one step",
    StepStatus.FALLBACK_BRAKE: "the solve failed and no previous plan was left: full braking",
}
#: The statuses of a failed step (counted in ``failed_steps``).
FALLBACK_STATUSES = (StepStatus.FALLBACK_SHIFT, StepStatus.FALLBACK_BRAKE)


class Measurement(NamedTuple):
    """What the controller knows at one step (arrays float64).

    ``v_hv_hist_mps`` and ``v_last_hist_mps`` are the 4 previous HV and last-AV velocities,
    most recent first; ``v_ref_mps`` the lead reference at horizon points ``0..N``. With the
    ``free_arx`` HV predictor (:mod:`mixedplatoon.control.hv_predictor`) ``v_hv_arx_mps`` is the
    free ARX's velocity now (the recursion's start) and ``v_hv_hist_mps`` its 4 previous ones;
    otherwise ``v_hv_arx_mps`` is not read (the layout has no such parameter). A named
    tuple, immutable like a frozen dataclass but made in a fifth of the time: the closed loop
    makes one per step.
    """

    p_av_m: np.ndarray
    v_av_mps: np.ndarray
    p_hv_m: float
    v_hv_mps: float
    v_hv_hist_mps: np.ndarray
    v_last_hist_mps: np.ndarray
    v_ref_mps: np.ndarray
    v_hv_arx_mps: float = float("nan")


#: The parameter blocks (:class:`~mixedplatoon.control.mpc_problem.ParameterLayout`) that hold the
#: fields of a :class:`Measurement`, in the order of its fields.
MEASURED_PARAMETERS = ("p_av", "v_av", "p_hv", "v_hv", "v_hv_hist", "v_last_hist", "v_ref",
                       "v_hv_arx")


def measured_views(theta: np.ndarray, slices) -> tuple[np.ndarray, ...]:
    """Views of ``theta`` (its last axis) for the fields of a :class:`Measurement`, in their
    order, as far as the layout ``slices`` holds them (``v_hv_arx`` only with ``free_arx``): a
    measurement's fields are zipped with them."""
    return tuple(theta[..., slices[name]] for name in MEASURED_PARAMETERS if name in slices)


@dataclasses.dataclass(frozen=True, eq=False)
class GpTerms:
    """GP mean (m/s) and spread (variance (m/s)^2 or std m/s) at the previous plan's N+1
    points, as one vector ``values = [mean; spread]`` (the GP part of the parameters)."""

    values: np.ndarray

    @classmethod
    def of(cls, mean_mps: np.ndarray, spread: np.ndarray) -> GpTerms:
        return cls(np.concatenate([np.asarray(mean_mps, np.float64),
                                   np.asarray(spread, np.float64)]))

    @classmethod
    def zeros(cls, horizon_steps: int) -> GpTerms:
        return cls(np.zeros(2 * (horizon_steps + 1)))

    @property
    def mean_mps(self) -> np.ndarray:
        return self.values[: self.values.size // 2]

    @property
    def spread(self) -> np.ndarray:
        return self.values[self.values.size // 2:]


class Plan(NamedTuple):
    """One step's plan: inputs, the states rolled out from them, and how it came about.

    A named tuple (immutable; made once per step, as cheaply as Python makes an object).
    """

    a_av_mps2: np.ndarray        # (M, N)
    v_av_mps: np.ndarray         # (M, N+1)
    p_av_m: np.ndarray           # (M, N+1)
    v_hv_arx_mps: np.ndarray     # (N+1,)
    v_hv_gp_mps: np.ndarray      # (N+1,)
    p_hv_m: np.ndarray           # (N+1,)
    var_p_hv_m2: np.ndarray      # (N+1,)
    tightening_m: np.ndarray     # (N+1,)
    gp_next: GpTerms | None      # the GP at this plan's points: the next step's GP terms
    slack_m: float               # largest gap shortfall of the planned trajectory (>= 0)
    violation: float             # largest bound violation (a, v); 0 when within bounds
    status: StepStatus
    solver_status: str           # "" for a clean solve; else what failed (and any recovery)
    valid_steps: int             # inputs of this plan a shifted fallback may still use
    x: np.ndarray                # raw decision vector and multipliers (warm start)
    lam_x: np.ndarray
    lam_g: np.ndarray
    hv_slack_m: float = 0.0      # the HV gap's shortfall alone (m; part of slack_m)

    @property
    def first_acceleration(self) -> np.ndarray:
        return self.a_av_mps2[:, 0]

    @property
    def failed(self) -> bool:
        return self.status in FALLBACK_STATUSES

    def gp_inputs(self) -> np.ndarray:
        """``(N+1, 2)`` GP inputs of this plan: (GP-corrected HV velocity, last-AV velocity)."""
        return np.column_stack([self.v_hv_gp_mps, self.v_av_mps[-1]])
