"""The summary's section on the authors' published runs: the plant GP calibrated to them and
the pipeline's run beside theirs (stage ``published``)."""

from __future__ import annotations

from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.report.report_format import markdown_table, read_csv, read_json, rel_diff


def published_section(run: VariantLayout) -> str:
    """The plant GP recovered from the authors' runs, and the pipeline's run beside theirs."""
    calibration = read_json(run.plant_calibration_json)
    comparison = read_csv(run.published_comparison_csv)
    if calibration is None or comparison is None:
        return "Not run for this variant (`published.enabled` is false)."
    ml2 = calibration["ml2"]
    parts = [
        f"Plant GP recovered from the {calibration['n_samples']} GP means the two published runs "
        f"show (`published/plant_calibration.json`): {calibration['kernel']}, on the "
        f"{calibration['n_training_points']} training points of `GP_training.m`. It is this "
        "variant's exact GP, so it is the simulated human of both controllers and the exact GP "
        "of the RMSE table above.", "",
        markdown_table(
            ["fit", "length scale (m/s)", "sigma_n^2 / sigma_f^2", "beta (m/s)",
             "RMS error vs the published means (m/s)"],
            [("calibrated to the published runs", calibration["lengthscale"],
              calibration["noise_to_signal"], calibration["beta"],
              calibration["rms_mean_error_mps"]),
             ("ML-II of the same family (reported, not used)", ml2["lengthscale"],
              ml2["noise_to_signal"], ml2["beta"], ml2.get("rms_mean_error_mps"))]),
        "", "The pipeline's run of the same scenario beside the published runs "
        "(`tables/published_comparison.csv`; figures `published_vs_pipeline_<controller>`):", ""]
    rows = []
    for r in comparison.itertuples():
        for name in ("final_p_av1", "final_p_av2", "final_p_hv", "min_gap_hv", "control_cost"):
            value, published = getattr(r, name), getattr(r, f"published_{name}")
            rows.append((r.controller, name, value, published, rel_diff(value, published)))
    parts += [markdown_table(["controller", "metric", "pipeline", "published", "rel. diff"],
                             rows), ""]
    parts += [markdown_table(
        ["controller", "RMS HV velocity diff (m/s)", "RMS AV 2 position diff (m)",
         "max AV 2 position diff (m)", "first step an AV velocity parts"],
        [(r.controller, r.rms_v_hv_mps, r.rms_p_av2_m, r.max_abs_p_av2_m,
          f"{int(r.first_parting_step)} (t = {r.first_parting_t_s:g} s)"
          if r.first_parting_step >= 0 else "never") for r in comparison.itertuples()])]
    return "\n".join(parts)
