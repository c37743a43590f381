"""The summary's section on SUMO as the simulated human: the cross-check of SUMO's IDM against
this project's IDM plant (stage ``check_sumo_idm``, ``sumo/check_idm.json``)."""

from __future__ import annotations

from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.report.report_format import fmt, missing, read_json


def sumo_section(run: VariantLayout) -> str:
    """The cross-check's largest differences and the run it was made on."""
    path = run.sumo_check_json
    record = read_json(path)
    if record is None:
        return missing(path)
    idm = ", ".join(f"{k} {fmt(v)}" for k, v in record["idm"].items())
    return (
        f"SUMO {record['sumo_version']}'s IDM and this project's IDM plant behind the same "
        f"trajectory of the last AV (`{record['trace']}`, {record['steps']} steps of "
        f"{fmt(record['dt_s'])} s, scheme {record['scheme']}; IDM {idm}): the HVs differ by at "
        f"most {fmt(record['max_abs_position_error_m'])} m in position and "
        f"{fmt(record['max_abs_velocity_error_mps'])} m/s in velocity; smallest gap "
        f"{fmt(record['min_gap_sumo_m'])} m (SUMO) and {fmt(record['min_gap_own_m'])} m (ours). "
        "The SUMO humans' Monte Carlo cells are in the table above (`sumo_idm`, `sumo_krauss`); "
        "their closed-loop runs are the scenarios with a `human` key (docs/sumo.md).")
