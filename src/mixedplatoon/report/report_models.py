"""The summary's human-driver model sections: the transfer function and the ARX (stage
``identify``), the GP correction's RMSE and prediction time (stage ``evaluate``)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.models.evaluate import exact_sparse_time_ratios, improvement_over_arx
from mixedplatoon.report.report_format import (
    fmt,
    markdown_table,
    missing,
    read_csv,
    read_json,
    rel_diff,
)

TF_KEYS = ("K", "Tz", "Tw", "gamma", "Td")


def identify_section(run: VariantLayout, paper: Mapping[str, Any], test_logs: list[str]) -> str:
    """The transfer function's parameters, the ARX coefficients and the ARX's RMSE on the
    test logs, each beside the paper's."""
    tf, arx = read_json(run.tf_json), read_json(run.arx_json)
    rmse = read_csv(run.arx_rmse_csv)
    if tf is None or arx is None or rmse is None:
        return missing(run.stage_dir("identify"))
    parts = [
        f"Transfer function (eq. 1), source `{tf['source']}`: fit RMSE on the driver-mean "
        f"profiles {fmt(tf['fit_rmse'])} m/s; the authors' values on the same profiles "
        f"{fmt(tf['reference_fit_rmse'])} m/s "
        f"({rel_diff(tf['fit_rmse'], tf['reference_fit_rmse'])}).",
        "",
        markdown_table(["parameter", "pipeline", "paper", "rel. diff"],
                       [(k, tf[k], paper["tf"][k], rel_diff(tf[k], paper["tf"][k]))
                        for k in TF_KEYS]),
        "",
    ]
    published = paper.get(f"arx_dt_{round(1000 * arx['dt'])}ms")
    rows = []
    for key in ("c", "b"):
        for i, value in enumerate(arx[key]):
            ref = published[key][i] if published else None
            rows.append((f"{key}{i + 1}", f"{value:.4f}", "" if ref is None else f"{ref:.4f}",
                         rel_diff(value, ref)))
    note = ("the published coefficients at this dt" if published
            else "no published coefficients at this dt")
    parts += [f"ARX (eq. 2) at dt = {arx['dt']:g} s, beside {note}:", "",
              markdown_table(["coefficient", "pipeline", "published", "rel. diff"], rows), ""]
    parts += ["Free-running ARX RMSE on the test logs (m/s):", "",
              markdown_table(["dataset", "pipeline", "paper", "rel. diff"],
                             [(r.dataset, r.rmse, paper["rmse"]["arx"].get(r.dataset),
                               rel_diff(r.rmse, paper["rmse"]["arx"].get(r.dataset)))
                              for r in rmse.itertuples()])]
    return "\n".join(parts)


def gp_section(run: VariantLayout, paper: Mapping[str, Any]) -> str:
    """The models' RMSE beside the paper's, their improvement over the ARX, and the exported
    predictors' time per call (:func:`mixedplatoon.models.evaluate.improvement_over_arx`,
    :func:`~mixedplatoon.models.evaluate.exact_sparse_time_ratios`)."""
    rmse, timing = read_csv(run.rmse_csv), read_csv(run.gp_timing_csv)
    if rmse is None or timing is None:
        return missing(run.rmse_csv)
    rows = []
    for r in rmse.itertuples():
        ref = paper["rmse"].get(r.model, {}).get(r.dataset)
        rows.append((r.model, r.dataset, r.rmse, ref, rel_diff(r.rmse, ref)))
    parts = ["RMSE of the HV velocity (eq. 8, m/s) on the test logs:", "",
             markdown_table(["model", "dataset", "pipeline", "paper", "rel. diff"], rows), ""]
    gain, published_gain = improvement_over_arx(rmse), paper["mean_rmse_improvement_over_arx"]
    if gain is not None:
        parts += [f"Improvement over the ARX (mean RMSE): exact GP "
                  f"{100 * gain['gp_arx']:.1f} % (paper "
                  f"{100 * published_gain['gp_arx']:.2f} %), sparse GP "
                  f"{100 * gain['sparse_gp_arx']:.1f} % (paper "
                  f"{100 * published_gain['sparse_gp_arx']:.2f} %).", ""]
    rows = [(r.model, r.path, int(r.points), r.seconds_per_call,
             paper["gp_seconds_per_call"].get(r.model) if int(r.points) == 1 and
             r.path == "numpy" else None)
            for r in timing.itertuples()]
    parts += ["Exported predictor, seconds per call (mean and variance; median after warm-up; "
              "`numpy`: `GPPredictor.predict`, `controller`: the GP-MPC's compiled CasADi "
              "batch; the paper's are MATLAB's `predict` on a laptop):", "",
              markdown_table(["model", "path", "points", "pipeline (s)", "paper (s)"], rows)]
    published = paper["gp_seconds_per_call"]
    for points, ratio in exact_sparse_time_ratios(timing).items():
        parts += ["", f"Exact/sparse time ratio (numpy) at {points} point(s): {ratio:.1f}x "
                      f"(paper, one point: {published['exact'] / published['sparse']:.1f}x)."]
    return "\n".join(parts)


def car_following_section(run: VariantLayout) -> str:
    """The IDM and Gipps fitted on the logs (issue 23): the pooled parameters, the spacing RMSE
    of the free-running models, and in words what the GP correction is worth on the ARX and on
    the IDM, and whether the IDM transfers across drivers better than the ARX
    (``generalisation/findings.json``, written by the generalisation stage)."""
    record = read_json(run.car_following_json)
    spacing = read_csv(run.spacing_rmse_csv)
    if record is None or spacing is None:
        return missing(run.car_following_json)
    fit = record["fit"]["pooled"]
    rows = [(model, name, f"{value:.4g}" + (" (at its bound)" if name in fit[model]["at_bounds"]
                                            else ""))
            for model, values in record["pooled"].items() for name, value in values.items()]
    parts = [f"IDM and Gipps calibrated on the training logs' spacing (pooled; leader length "
             f"{record['spacing']['vehicle_length_m']:g} m). Training spacing RMSE: "
             + ", ".join(f"{m} {fmt(f['rmse_spacing_m'])} m (velocity {fmt(f['rmse_velocity_mps'])}"
                         " m/s)" for m, f in fit.items()) + ".", "",
             markdown_table(["model", "parameter", "pooled fit"], rows), "",
             "Spacing RMSE (m) of the free-running models on the test logs "
             "(`tables/spacing_rmse.csv`; the ARX's velocity integrated):", "",
             markdown_table(["model", "dataset", "spacing RMSE (m)"],
                            [(r.model, r.dataset, r.rmse_m) for r in spacing.itertuples()]), ""]
    found = read_json(run.generalisation_findings_json)
    cf = (found or {}).get("car_following")
    if cf is None:
        return "\n".join(parts + ["(no car-following findings: "
                                  f"{missing(run.generalisation_findings_json)})"])
    first = next(s for s in cf["splits"] if s["split"] == cf["correction"]["split"])
    parts.append(f"- The GP correction takes {100 * first['gain_on_arx']:.1f} % off the ARX's "
                 f"mean RMSE ({fmt(first['arx'])} -> {fmt(first['gp_arx'])} m/s) and "
                 f"{100 * first['gain_on_idm']:.1f} % off the IDM's ({fmt(first['idm'])} -> "
                 f"{fmt(first['idm_gp'])} m/s) in split `{first['split']}`: it is worth more "
                 f"on the {'ARX' if cf['correction']['larger_on'] == 'arx' else 'IDM'} (more on "
                 f"the IDM in {len(cf['correction']['idm_gains_more_in'])} of "
                 f"{len(cf['splits'])} splits).")
    transfer = cf["transfer"]
    if transfer is not None:
        increase = transfer["increase_over_paper"]

        def mean(model: str) -> str:
            grew = "" if increase is None else f", {100 * increase[model]:+.1f} % over `paper`"
            return f"{fmt(transfer['mean_rmse'][model])} m/s{grew}"

        verdict = ("transfers better" if transfer["idm_transfers_better"]
                   else "does not transfer better in every split")
        parts.append(f"- On held-out drivers (splits {', '.join(transfer['splits'])}): mean test "
                     f"RMSE IDM {mean('idm')}, ARX {mean('arx')}; the IDM is below the ARX in "
                     f"{len(transfer['idm_lower_in'])} of {len(transfer['splits'])}: it "
                     f"{verdict}.")
    return "\n".join(parts)
