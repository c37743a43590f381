"""Stage ``sumo_check`` (issue 23): SUMO's IDM against this project's own IDM plant.

Two implementations nobody shares, on the same trajectory of the last AV (the closed-loop trace
of a configured scenario and controller, ``closed_loop/<scenario>/<controller>.csv``), from the
trace's initial HV state: SUMO's IDM (:func:`mixedplatoon.sim.sumo_human.follow_trajectory`; IDM has
no noise; ``--step-method.ballistic``, one IDM update per step) and
:class:`mixedplatoon.sim.idm_human.IdmHuman` with the same ballistic positions
(:func:`mixedplatoon.sim.idm_human.follow_ballistic`), both with the pooled IDM fit of
``identify/car_following.json``. Writes ``sumo/check_idm.json``: the largest absolute
differences of the HV's positions (m) and velocities (m/s) over the run, which a band of
``workflow/expected.yaml`` bounds.

Command line::

    python -m mixedplatoon.studies.sumo_check --trace <closed-loop csv> --car-following <json> \\
        --params '<control json>' --sumo '<monte_carlo.sumo json>' --out <dir>/check_idm.json
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from mixedplatoon.core.artifacts import read_csv
from mixedplatoon.core.cli import stage_parser
from mixedplatoon.core.provenance import write_json_atomic, write_manifest
from mixedplatoon.sim.idm_human import IdmHuman, follow_ballistic
from mixedplatoon.sim.sumo_human import (
    SUMO_VERSION,
    SumoHuman,
    SumoSession,
    follow_trajectory,
    idm_vtype,
    read_idm_parameters,
)


def cross_check(p_av_m: np.ndarray, v_av_mps: np.ndarray, p0_hv_m: float, v0_hv_mps: float,
                idm, dt_s: float, sumo: dict) -> dict:
    """Both HVs behind the trajectory (positions, velocities of the last AV at 0..K): their
    largest differences and the run's extremes."""
    human = SumoHuman("sumo_idm", idm_vtype(idm, dt_s, float(sumo["emergency_decel_mps2"])),
                      dt_s, float(sumo["road_length_m"]), float(sumo["speed_limit_mps"]),
                      float(sumo["leader_length_m"]))
    started = time.perf_counter()
    p_sumo, v_sumo = follow_trajectory(human, p_av_m, v_av_mps, p0_hv_m, v0_hv_mps)
    sumo_s = time.perf_counter() - started
    own = IdmHuman(idm, dt_s, float(sumo["leader_length_m"]))
    p_own, v_own = follow_ballistic(own, p_av_m, v_av_mps, p0_hv_m, v0_hv_mps)
    dp, dv = np.abs(p_sumo - p_own), np.abs(v_sumo - v_own)
    return {"steps": len(p_av_m) - 1, "dt_s": dt_s, "scheme": "ballistic",
            "max_abs_position_error_m": float(dp.max()),
            "max_abs_velocity_error_mps": float(dv.max()),
            "worst_step": int(np.argmax(dp)),
            "min_gap_sumo_m": float(np.min(p_av_m - p_sumo)),
            "min_gap_own_m": float(np.min(p_av_m - p_own)),
            "min_v_hv_mps": float(v_own.min()), "max_v_hv_mps": float(v_own.max()),
            "final_p_hv_sumo_m": float(p_sumo[-1]), "final_p_hv_own_m": float(p_own[-1]),
            "sumo_seconds": sumo_s}


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--trace", type=Path, required=True, help="a closed-loop trace (.csv)")
    parser.add_argument("--car-following", type=Path, required=True)
    parser.add_argument("--params", required=True, help="control parameters (JSON): dt_s")
    parser.add_argument("--sumo", required=True, help="config monte_carlo.sumo (JSON)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        dt = float(json.loads(args.params)["dt_s"])
        sumo = json.loads(args.sumo)
        idm = read_idm_parameters(args.car_following)
        trace = read_csv(args.trace, "closed-loop trace", "simulate_platoon", ["t", "p_hv",
                                                                              "v_hv"])
        last = max(int(c[4:]) for c in trace.columns if c.startswith("p_av"))
        p_av, v_av = trace[f"p_av{last}"].to_numpy(), trace[f"v_av{last}"].to_numpy()
        if not np.allclose(np.diff(trace["t"].to_numpy()), dt):
            raise ValueError(f"{args.trace}: its sample time is not the loop's dt_s = {dt}")
        record = {"trace": str(args.trace), "sumo_version": SUMO_VERSION,
                  "idm": idm.__dict__, "leader": f"AV {last}",
                  **cross_check(p_av, v_av, float(trace["p_hv"].iloc[0]),
                                float(trace["v_hv"].iloc[0]), idm, dt, sumo)}
    except ValueError as err:
        print(f"sumo_check: {err}", file=sys.stderr)
        return 2
    finally:
        SumoSession.close()
    write_json_atomic(args.out, record)
    write_manifest(args.out.parent, "sumo_check", [args.trace, args.car_following], [args.out],
                   {"sumo": sumo, "dt_s": dt})
    print(f"sumo_check: {json.dumps(record)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
