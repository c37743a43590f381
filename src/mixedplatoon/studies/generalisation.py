"""Generalisation across drivers, collection: every split's RMSE in one table, its figure and
the stage manifest.

Command line (Snakemake rule ``tabulate_generalisation``)::

    python -m mixedplatoon.studies.generalisation --splits '<json>' --dataset g1 \\
        --paper-rmse results/<v>/tables/rmse.csv --paper-profiles-from all \\
        --split-dir results/<v>/generalisation --out results/<v>/tables/generalisation.csv \\
        --fig-dir results/<v>/figures

``--splits`` is the list of the run's splits (:meth:`mixedplatoon.data.splits.Split.to_json`),
``paper`` first. The ``paper`` split's rows are the main run's ``tables/rmse.csv`` (its
identification used ``--paper-profiles-from``, the variant's ``profiles_from``); every other
split's are ``<split-dir>/<split>/tables/rmse.csv``, written by the split's evaluate job
(identification on the training logs' profiles only). The manifest and ``findings.json``
(:func:`findings`: the GP models' improvement per split, where the GP correction does not
transfer) go to ``--split-dir``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mixedplatoon.core.artifacts import read_csv
from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.core.contract import RMSE_MODELS
from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.core.provenance import atomic_outputs, write_json_atomic, write_manifest
from mixedplatoon.data.logs import scenario_of
from mixedplatoon.data.splits import PAPER

#: Columns of ``tables/generalisation.csv``: the contract's (DESIGN.md section 5), then the
#: identification's ``profiles_from`` and the split's training logs. (Kept here, not in
#: ``contract``: every stage imports that module, and a new name there would rerun them all.)
GENERALISATION_COLUMNS = ("split", "held_out", "model", "dataset", "rmse", "profiles_from",
                          "train")
MODEL_LABELS = {"arx": "ARX", "gp_arx": "GP+ARX", "sparse_gp_arx": "sparse GP+ARX", "idm": "IDM",
                "gipps": "Gipps", "idm_gp": "IDM+GP"}


class GeneralisationError(ValueError):
    """A split's RMSE table that does not hold what the split names."""


def split_rows(split: Mapping, rmse: pd.DataFrame, source: str, profiles_from: str
               ) -> pd.DataFrame:
    """One split's rows of the generalisation table from its ``rmse.csv`` (``source``).

    Raises GeneralisationError naming ``source`` when a (model, test log or ``mean``) row is
    missing or extra.
    """
    missing = [c for c in ("model", "dataset", "rmse") if c not in rmse.columns]
    if missing:
        raise GeneralisationError(f"{source}: missing column(s) {missing}")
    expected = {(m, d) for m in RMSE_MODELS for d in [*split["test"], "mean"]}
    found = set(zip(rmse["model"], rmse["dataset"]))
    if found != expected:
        raise GeneralisationError(
            f"{source}: split {split['name']!r}: (model, dataset) rows {sorted(found)}; expected "
            f"{sorted(expected)} (its test logs {list(split['test'])} and 'mean')")
    order = {(m, d): i for i, (m, d) in enumerate(
        (m, d) for m in RMSE_MODELS for d in [*split["test"], "mean"])}
    rows = rmse.assign(_order=[order[k] for k in zip(rmse["model"], rmse["dataset"])])
    rows = rows.sort_values("_order")
    return pd.DataFrame({
        "split": split["name"], "held_out": split["held_out"], "model": rows["model"].to_numpy(),
        "dataset": rows["dataset"].to_numpy(), "rmse": rows["rmse"].to_numpy(dtype=float),
        "profiles_from": profiles_from, "train": " ".join(split["train"]),
    }, columns=list(GENERALISATION_COLUMNS))


def _variant(split_dir: str | Path) -> VariantLayout:
    """The variant whose ``generalisation/`` folder is ``split_dir``."""
    return VariantLayout(Path(split_dir).parent)


def collect(splits: Sequence[Mapping], paper_rmse: Path, paper_profiles_from: str,
            split_dir: Path) -> tuple[pd.DataFrame, list[Path]]:
    """The generalisation table (columns :data:`GENERALISATION_COLUMNS`) and the files read."""
    parts, read = [], []
    for split in splits:
        if split["name"] == PAPER:
            path, profiles_from = Path(paper_rmse), paper_profiles_from
        else:
            path, profiles_from = _variant(split_dir).split(split["name"]).rmse_csv, "train"
        if not path.is_file():
            raise GeneralisationError(f"{path}: split {split['name']!r}: RMSE table not found "
                                      "(run the split's evaluate job first)")
        table = read_csv(path, "RMSE table", f"split {split['name']!r}'s evaluate job")
        parts.append(split_rows(split, table, str(path), profiles_from))
        read.append(path)
    return pd.concat(parts, ignore_index=True), read


def improvements(table: pd.DataFrame) -> pd.DataFrame:
    """Per split (table order): ``held_out``, the mean RMSE over its test logs of each model,
    and the GP models' improvement over the ARX (``<model>_improvement``, a fraction; negative:
    worse than the ARX)."""
    means = table[table["dataset"] == "mean"]
    rows = []
    for split, group in means.groupby("split", sort=False):
        rmse = group.set_index("model")["rmse"]
        row = {"split": split, "held_out": group["held_out"].iloc[0],
               "profiles_from": group["profiles_from"].iloc[0],
               **{m: float(rmse[m]) for m in RMSE_MODELS}}
        for model in RMSE_MODELS[1:]:
            row[f"{model}_improvement"] = 1.0 - row[model] / row["arx"]
        rows.append(row)
    return pd.DataFrame(rows)


#: A split whose GP+ARX mean RMSE improves on the ARX's by less than this fraction is one where
#: the GP correction does not transfer (the summary says so in words).
NO_TRANSFER_BELOW = 0.05


def findings(table: pd.DataFrame) -> dict[str, Any]:
    """What ``tables/generalisation.csv`` says, the record ``generalisation/findings.json``
    holds (the summary renders it).

    Parameters
    ----------
    table : DataFrame
        ``tables/generalisation.csv`` as written.

    Returns
    -------
    dict
        ``no_transfer_below`` (:data:`NO_TRANSFER_BELOW`); ``splits``: :func:`improvements`'
        rows; ``no_transfer``: the splits whose GP+ARX improves on the ARX by less than that
        (``split``, and ``worse``: GP+ARX no better than the ARX at all); ``worse_logs``: the
        test logs of the other splits where GP+ARX is no better than the ARX (``split``,
        ``dataset``, ``gp_arx``, ``arx``); ``smallest_improvement``: the split whose GP+ARX
        improvement is smallest, and that improvement.
    """
    summary = improvements(table)
    failing = summary[summary["gp_arx_improvement"] < NO_TRANSFER_BELOW]
    logs = table[(table["model"] == "gp_arx") & (table["dataset"] != "mean")].merge(
        table[table["model"] == "arx"], on=["split", "dataset"], suffixes=("", "_arx"))
    logs = logs[(logs["rmse"] >= logs["rmse_arx"]) & ~logs["split"].isin(failing["split"])]
    smallest = summary.loc[summary["gp_arx_improvement"].idxmin()]
    return {
        "no_transfer_below": NO_TRANSFER_BELOW,
        "splits": summary.to_dict("records"),
        "no_transfer": [{"split": r.split, "worse": bool(r.gp_arx >= r.arx)}
                        for r in failing.itertuples()],
        "worse_logs": [{"split": r.split, "dataset": r.dataset, "gp_arx": float(r.rmse),
                        "arx": float(r.rmse_arx)} for r in logs.itertuples()],
        "smallest_improvement": {"split": smallest["split"],
                                 "gp_arx_improvement": float(smallest["gp_arx_improvement"])},
        "car_following": car_following_findings(summary),
    }


def car_following_findings(summary: pd.DataFrame) -> dict[str, Any]:
    """What the car-following rows say (issue 23), from :func:`improvements`' rows.

    Returns
    -------
    dict
        ``splits``: per split the mean RMSE (m/s) of ``arx``, ``gp_arx``, ``idm``, ``gipps``,
        ``idm_gp`` and the GP correction's gain on each base model, ``gain_on_arx`` = 1 -
        gp_arx / arx and ``gain_on_idm`` = 1 - idm_gp / idm (fractions); ``correction``:
        ``larger_on`` (``arx`` or ``idm``, the base model whose correction gains more in the
        ``paper`` split, else the first) and the splits where each gains more; ``transfer``
        (None without a split holding out drivers): over the splits that hold out drivers,
        the mean of their test RMSE for ``arx`` and ``idm``, each one's increase over its
        ``paper`` split RMSE (a fraction; None without the paper split), the splits where the
        IDM is below the ARX, and ``idm_transfers_better``: IDM below the ARX in all of them.
    """
    rows = []
    for r in summary.to_dict("records"):
        rows.append({"split": r["split"], "held_out": r["held_out"],
                     **{m: r[m] for m in ("arx", "gp_arx", "idm", "gipps", "idm_gp")},
                     "gain_on_arx": 1.0 - r["gp_arx"] / r["arx"],
                     "gain_on_idm": 1.0 - r["idm_gp"] / r["idm"]})
    by_split = {r["split"]: r for r in rows}
    first = by_split.get(PAPER, rows[0])
    larger = "arx" if first["gain_on_arx"] >= first["gain_on_idm"] else "idm"
    drivers = [r for r in rows if r["split"] != PAPER
               and held_out_label(r["split"], r["held_out"]).startswith("driver")]
    transfer = None
    if drivers:
        means = {m: float(np.mean([r[m] for r in drivers])) for m in ("arx", "idm")}
        paper = by_split.get(PAPER)
        lower = [r["split"] for r in drivers if r["idm"] < r["arx"]]
        transfer = {"splits": [r["split"] for r in drivers], "mean_rmse": means,
                    "increase_over_paper": None if paper is None else {
                        m: means[m] / paper[m] - 1.0 for m in ("arx", "idm")},
                    "idm_lower_in": lower, "idm_transfers_better": len(lower) == len(drivers)}
    return {"splits": rows,
            "correction": {"larger_on": larger, "split": first["split"],
                           "arx_gains_more_in": [r["split"] for r in rows
                                                 if r["gain_on_arx"] >= r["gain_on_idm"]],
                           "idm_gains_more_in": [r["split"] for r in rows
                                                 if r["gain_on_arx"] < r["gain_on_idm"]]},
            "transfer": transfer}


def held_out_label(split: str, held_out: str) -> str:
    """A short axis label of what a split holds out: ``main run`` (the paper's split), ``driver
    YN``, ``scenario 2`` (test logs of one driving scenario) or the test log ids."""
    if split == PAPER:
        return "(main run)"
    ids = held_out.split()
    if not all("_" in i for i in ids):
        return f"driver{'s' if len(ids) > 1 else ''} {held_out}"
    scenarios = sorted({scenario_of(i) for i in ids})
    return f"scenario {scenarios[0]}" if len(scenarios) == 1 else held_out


def plot_generalisation(table: pd.DataFrame, dataset: str, stem: Path) -> list[Path]:
    """Mean RMSE per model and split (bars), each test log's (dots); the paper split shaded."""
    from mixedplatoon.core.plotting import save_figure, subplots

    splits = list(dict.fromkeys(table["split"]))
    fig, axes = subplots(1, figsize=(max(6.0, 1.25 * len(splits) + 2.0), 3.6))
    ax = axes[0, 0]
    width = 0.8 / len(RMSE_MODELS)
    for j, model in enumerate(RMSE_MODELS):
        rows = table[table["model"] == model]
        x = np.arange(len(splits)) + (j - (len(RMSE_MODELS) - 1) / 2) * width
        mean = [float(rows[(rows["split"] == s) & (rows["dataset"] == "mean")]["rmse"].iloc[0])
                for s in splits]
        ax.bar(x, mean, width * 0.9, color=f"C{j}", label=f"{MODEL_LABELS[model]} (mean)")
        for xi, split in zip(x, splits):
            logs = rows[(rows["split"] == split) & (rows["dataset"] != "mean")]["rmse"]
            ax.plot(np.full(len(logs), xi), logs, "o", ms=3, color="k", alpha=0.6,
                    label="one test log" if (j, split) == (0, splits[0]) else None)
    if PAPER in splits:
        i = splits.index(PAPER)
        ax.axvspan(i - 0.45, i + 0.45, color="0.85", zorder=0, lw=0)
    held_out = table.drop_duplicates("split").set_index("split")["held_out"]
    ax.set_xticks(np.arange(len(splits)))
    ax.set_xticklabels([f"{s}\n{held_out_label(s, held_out[s])}" for s in splits], fontsize=8)
    ax.set_ylabel("RMSE of v_HV (m/s)")
    ax.set_title(f"dataset {dataset}: RMSE on each split's test logs (shaded: the paper's split, "
                 "from the main run)", fontsize=9)
    ax.legend(fontsize=7, ncol=4, loc="upper left")
    ax.set_ylim(0.0, 1.25 * float(table["rmse"].max()))
    return save_figure(fig, stem)


def run(splits: Sequence[Mapping], dataset: str, paper_rmse: Path, paper_profiles_from: str,
        split_dir: Path, out: Path, fig_dir: Path) -> list[Path]:
    table, read = collect(splits, paper_rmse, paper_profiles_from, split_dir)
    outputs = plot_generalisation(table, dataset, Path(fig_dir) / "generalisation_rmse")
    with atomic_outputs(out) as (tmp,):
        table.to_csv(tmp, index=False, float_format="%.6f")
    outputs.append(Path(out))
    # Judged on the table as written (6 decimals), the numbers the summary shows.
    found = findings(pd.read_csv(out))
    findings_json = _variant(split_dir).generalisation_findings_json
    write_json_atomic(findings_json, found)
    outputs.append(findings_json)
    summary = pd.DataFrame(found["splits"])
    print("generalisation: mean RMSE over each split's test logs (m/s) and improvement over ARX:")
    print(summary.to_string(index=False, float_format="%.4f"))
    write_manifest(split_dir, "generalisation", read, outputs,
                   {"dataset": dataset, "splits": list(splits),
                    "paper_profiles_from": paper_profiles_from})
    return outputs


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--splits", required=True, help="the run's splits as a JSON list")
    parser.add_argument("--dataset", required=True, help="the dataset's name")
    parser.add_argument("--paper-rmse", type=Path, required=True,
                        help="the main run's tables/rmse.csv (the paper split's rows)")
    parser.add_argument("--paper-profiles-from", required=True,
                        help="profiles_from of the main run's identification")
    parser.add_argument("--split-dir", type=Path, required=True,
                        help="results/<v>/generalisation: <split>/tables/rmse.csv per split")
    add_shared(parser, "--out", "--fig-dir")
    args = parser.parse_args(argv)
    return run_guarded("generalisation: invalid input", lambda: run(
        json.loads(args.splits), args.dataset, args.paper_rmse, args.paper_profiles_from,
        args.split_dir, args.out, args.fig_dir), (GeneralisationError,))


if __name__ == "__main__":
    raise SystemExit(main())
