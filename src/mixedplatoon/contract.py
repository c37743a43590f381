"""The names of the artifact contract (DESIGN.md section 3), defined once.

Rules (``workflow/rules/*.smk``), the stages that write the artifacts, the checks and the report
all read the controller names and the column lists here, so they cannot drift apart.
"""

from __future__ import annotations

#: Closed-loop controllers, in table order: the nominal MPC and the chance-constrained GP-MPC.
CONTROLLERS = ("nominal", "gpmpc")
#: Models of the RMSE table.
RMSE_MODELS = ("arx", "gp_arx", "sparse_gp_arx")

CLOSED_LOOP_HEAD = ("scenario", "controller", "n_av")
CLOSED_LOOP_TAIL = ("final_p_hv", "min_gap_av", "min_gap_hv", "mean_step_s", "median_step_s",
                    "max_step_s", "std_step_s", "control_cost", "failed_steps", "slack_steps",
                    "max_slack_m", "max_tightening_m", "steps", "timing_repeats",
                    "max_step_any_repeat_s")
#: Columns of ``tables/gp_timing.csv``: the contract's, then how the GP was evaluated
#: (``numpy``: ``GPPredictor.predict``; ``controller``: the GP-MPC's compiled CasADi batch).
GP_TIMING_COLUMNS = ("model", "points", "seconds_per_call", "path")
#: Columns of ``tables/mpc_solver_benchmark.csv``.
SOLVER_BENCHMARK_COLUMNS = ("solver", "rebuilt_every_step", "options", "steps", "mean_step_s",
                            "median_step_s", "max_step_s", "std_step_s", "build_s",
                            "failed_steps", "max_abs_accel_diff_mps2", "error")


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
