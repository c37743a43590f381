"""The summary's section on where the run variants differ: their parameters and what those
do to the headline numbers."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.report.report_format import markdown_table, read_csv, read_json


def flatten(mapping: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> {"a.b.c": value}."""
    flat = {}
    for key, value in mapping.items():
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def parameter_differences(config: Mapping[str, Any]) -> list[tuple[str, ...]]:
    """Rows (stage.key, value per variant) for every parameter on which the variants differ."""
    from mixedplatoon.core.config import stage_params

    variants = list(config["run_variants"])
    per_variant = {v: {} for v in variants}
    for stage in config["defaults"]:
        for v in variants:
            per_variant[v].update(flatten(stage_params(config, v, stage), f"{stage}."))
    keys = sorted(set().union(*per_variant.values()))
    return [(f"`{key}`", *(json.dumps(per_variant[v].get(key)) for v in variants))
            for key in keys if len({json.dumps(per_variant[v].get(key)) for v in variants}) > 1]


def headline_metrics(run: VariantLayout) -> dict[str, float | None]:
    """The few numbers that tell the variants apart, read from one variant's artifacts."""
    metrics: dict[str, float | None] = {}
    tf = read_json(run.tf_json)
    if tf:
        metrics["TF fit RMSE on the mean profiles (m/s)"] = tf["fit_rmse"]
    rmse = read_csv(run.rmse_csv)
    if rmse is not None:
        for model in ("arx", "gp_arx", "sparse_gp_arx"):
            row = rmse[(rmse["model"] == model) & (rmse["dataset"] == "mean")]
            metrics[f"{model} mean RMSE (m/s)"] = float(row["rmse"].iloc[0]) if len(row) else None
    table = read_csv(run.closed_loop_csv)
    if table is not None:
        for r in table.itertuples():
            for column in ("min_gap_hv", "final_p_hv", "control_cost", "median_step_s"):
                metrics[f"{r.scenario} {r.controller} {column}"] = float(getattr(r, column))
    return metrics


def differences_section(results: Path, config: Mapping[str, Any]) -> str:
    variants = list(config["run_variants"])
    parts = ["Parameters on which the variants differ (everything else is shared):", ""]
    rows = parameter_differences(config)
    parts += [markdown_table(["parameter", *variants], rows) if rows else "_none_", ""]
    metrics = {v: headline_metrics(VariantLayout(results / v)) for v in variants}
    names = list(dict.fromkeys(k for v in variants for k in metrics[v]))
    parts += ["What those differences do to the headline numbers (read from the artifacts):", "",
              markdown_table(["metric", *variants],
                             [(name, *(metrics[v].get(name) for v in variants)) for name in names])]
    return "\n".join(parts)
