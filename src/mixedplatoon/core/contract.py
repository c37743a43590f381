"""The names of the artifact contract (DESIGN.md section 3), defined once.

Rules (``workflow/rules/*.smk``), the stages that write the artifacts, the checks and the report
all read the controller names and the column lists here, so they cannot drift apart.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping

#: Closed-loop controllers, in table order: the nominal MPC, the chance-constrained GP-MPC
#: (Gaussian tightening, eq. 17g) and the GP-MPC tightened by the split-conformal quantiles of
#: ``control/conformal.json`` (issue 24).
CONTROLLERS = ("nominal", "gpmpc", "gpmpc_conformal")
#: The controllers of the authors' published runs (``published_runs``, ``published.smk``).
PUBLISHED_CONTROLLERS = ("nominal", "gpmpc")
#: The controllers that read ``control/conformal.json``.
CONFORMAL_CONTROLLERS = ("gpmpc_conformal",)
#: Models of the RMSE table: the ARX and its GP corrections, then the car-following models
#: fitted on the same logs and the IDM's GP correction (issue 23).
RMSE_MODELS = ("arx", "gp_arx", "sparse_gp_arx", "idm", "gipps", "idm_gp")
#: Columns of ``tables/spacing_rmse.csv``: the free-running models' AV 2 - HV spacing RMSE (m).
SPACING_RMSE_COLUMNS = ("model", "dataset", "rmse_m")
#: Its models: the free-running ones.
SPACING_RMSE_MODELS = ("arx", "idm", "gipps")
#: Keys of ``identify/car_following.json`` (the SUMO human reads ``pooled``).
CAR_FOLLOWING_KEYS = ("pooled", "per_driver", "spacing", "simulation", "fit", "settings",
                      "idm_gp")

CLOSED_LOOP_HEAD = ("scenario", "controller", "n_av")
CLOSED_LOOP_TAIL = ("final_p_hv", "min_gap_av", "min_gap_hv", "mean_step_s", "median_step_s",
                    "max_step_s", "std_step_s", "control_cost", "failed_steps", "slack_steps",
                    "max_slack_m", "max_tightening_m", "steps", "timing_repeats",
                    "max_step_any_repeat_s", "retried_steps")
#: Columns of ``tables/gp_timing.csv``: the contract's, then how the GP was evaluated
#: (``numpy``: ``GPPredictor.predict``; ``controller``: the GP-MPC's compiled CasADi batch).
GP_TIMING_COLUMNS = ("model", "points", "seconds_per_call", "path")
#: ``tables/published_comparison.csv``: the metrics compared with the published runs (each
#: beside ``published_<name>``), then the step-by-step distances (DESIGN.md section 5).
PUBLISHED_COMPARED = ("final_p_av1", "final_p_av2", "final_p_hv", "min_gap_hv", "control_cost")
PUBLISHED_COMPARISON_COLUMNS = (
    "controller", *(c for name in PUBLISHED_COMPARED for c in (name, f"published_{name}")),
    "rms_v_hv_mps", "rms_p_av2_m", "max_abs_p_av2_m", "first_parting_step", "first_parting_t_s")
#: Keys of ``published/plant_calibration.json``.
PLANT_CALIBRATION_KEYS = ("kernel", "lengthscale", "noise_to_signal", "beta", "n_samples",
                          "rms_mean_error_mps")
#: Columns of ``tables/mpc_solver_benchmark.csv``.
SOLVER_BENCHMARK_COLUMNS = ("solver", "rebuilt_every_step", "options", "steps", "mean_step_s",
                            "median_step_s", "max_step_s", "std_step_s", "build_s",
                            "failed_steps", "max_abs_accel_diff_mps2", "error")

#: Columns of ``tables/scaling.csv``: the contract's (DESIGN.md section 5; ``max_accel_diff``
#: over the first, applied, accelerations) and ours: the solver's median iterations a step
#: (NaN where it reports none), the same difference over the whole plan, the number of
#: problems compared, the reference case they are taken against (``none`` where it solved
#: none), the median step in machine-speed kernels (``mixedplatoon.core.speed_index``), whether the
#: case timed a fixed sample of the cell's problems (``sampled``; ``steps`` says how many),
#: and whether it ran (``ran``, or ``error`` with the solver's message).
SCALING_COLUMNS = ("n_av", "horizon", "solver", "formulation", "median_step_s", "max_step_s",
                   "build_s", "steps", "failed_steps", "median_iterations", "max_accel_diff",
                   "max_plan_diff", "compared_steps", "reference", "median_step_kernels",
                   "sampled", "status", "error")




def scaling_case_covers(case: Mapping[str, object], n_av: int, horizon: int) -> bool:
    """Whether a ``control.scaling.cases`` entry is configured for the cell (``n_av``, ``N``):
    every cell up to its ``max_accelerations`` (``n_av * N``; no limit without one). The
    scaling stage runs it there, and ``tables/scaling.csv`` has its row there, on every
    machine; a case has no row in a cell beyond its limit."""
    limit = case.get("max_accelerations")
    return limit is None or int(n_av) * int(horizon) <= int(limit)


class RowStatus(enum.StrEnum):
    """Whether a timed row of ``tables/scaling.csv`` ran: ``ran``, or ``error`` (the solver
    refused the problem; its message in ``error``)."""

    RAN = "ran"
    ERROR = "error"


#: Trace columns that hold text, not numbers.
TRACE_TEXT_COLUMNS = ("status", "solver_status")


def trace_columns(n_av: int) -> list[str]:
    """Columns of ``closed_loop/<scenario>/<controller>.csv``: the contract's, then the extra
    ones (slack, solver status)."""
    vehicles = [f"{q}_av{i}" for i in range(1, n_av + 1) for q in ("p", "v", "a")]
    return ["t", "v_ref", *vehicles, "p_hv", "v_hv", "gap_hv", "tightening", "step_s", "status",
            "slack_m", "solver_status"]


def closed_loop_columns(max_n_av: int) -> list[str]:
    """Columns of ``tables/closed_loop.csv`` for scenarios of up to ``max_n_av`` AVs."""
    return [*CLOSED_LOOP_HEAD, *(f"final_p_av{i + 1}" for i in range(max_n_av)),
            *CLOSED_LOOP_TAIL]


#: Monte Carlo (DESIGN.md section 5): one row per run of ``safety/<scenario>/<cell>.csv``, the
#: contract's columns, then the smallest AV-AV gap and the samples below Delta as ranges
#: (``"31-34 40"``: what the worst step's share of runs is taken from), then where no
#: controller can (issue 24): the steps whose plan needed HV-gap slack above
#: ``feasibility_tol``, whether there was one (``infeasible``, 0/1) and whether the HV's position
#: passed the last AV's (``overran``, 0/1).
SAFETY_RUN_COLUMNS = ("seed", "min_gap_hv", "violation_steps", "any_violation", "final_p_hv",
                      "control_cost", "failed_steps", "min_gap_av", "violated_steps",
                      "hv_slack_steps", "infeasible", "overran")
#: The feasible-only and the infeasibility columns of ``tables/safety.csv`` (issue 24).
SAFETY_FEASIBLE_COLUMNS = ("feasible_runs", "feasible_p_any_violation", "feasible_ci_low",
                           "feasible_ci_high", "feasible_max_step_violation_rate",
                           "feasible_max_step_ci_low", "feasible_max_step_ci_high",
                           "p_infeasible", "infeasible_ci_low", "infeasible_ci_high",
                           "p_overran")
#: Columns of ``tables/safety.csv``: the cell, the contract's columns (Clopper-Pearson 95 %
#: intervals), then the worst step, the mean cost's 95 % interval, the cell's role and seeds,
#: then (issue 24) the runs that stayed feasible (no HV-gap slack, :data:`SAFETY_RUN_COLUMNS`),
#: their any-sample and worst-step violation rates with Clopper-Pearson intervals, and the
#: shares of runs that were infeasible and that overran.
SAFETY_COLUMNS = ("scenario", "controller", "human", "p_def", "runs", "p_any_violation",
                  "ci_low", "ci_high", "max_step_violation_rate", "max_step_ci_low",
                  "max_step_ci_high", "mean_min_gap_hv", "q05_min_gap_hv", "mean_control_cost",
                  "failed_steps", "worst_step", "mean_violation_steps",
                  "mean_control_cost_ci_low", "mean_control_cost_ci_high", "min_min_gap_av",
                  "role", "first_seed", "last_seed", *SAFETY_FEASIBLE_COLUMNS)

#: Keys of ``sumo/check_idm.json`` (stage ``check_sumo_idm``,
#: :mod:`mixedplatoon.studies.sumo_check`): SUMO's IDM against this project's IDM plant behind the
#: same AV trajectory.
SUMO_CHECK_KEYS = ("sumo_version", "scheme", "dt_s", "steps", "max_abs_position_error_m",
                   "max_abs_velocity_error_mps", "min_gap_sumo_m", "min_gap_own_m")

#: Prediction coverage (issue 24, ``tables/prediction_coverage.csv``): per predictor, log set
#: (``train``/``test`` logs of the run's split), bound (``gaussian``: ``p_pred +
#: Phi^-1(p_def) sqrt(Sigma_j)``; ``conformal``: ``p_pred + q_j``), nominal level and horizon
#: step ``j``: the share of samples whose HV position error ``p_true - p_pred`` the bound
#: covers, its Clopper-Pearson 95 % interval, the bound's mean width over the prediction (m),
#: and the error's mean and standard deviation (m).
PREDICTION_COVERAGE_COLUMNS = ("predictor", "log_set", "bound", "p_def", "j", "samples",
                               "covered", "coverage", "ci_low", "ci_high", "mean_width_m",
                               "mean_error_m", "std_error_m", "calibration_scores")
#: The bounds of the coverage table.
COVERAGE_BOUNDS = ("gaussian", "conformal")
