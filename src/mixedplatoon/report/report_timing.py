"""The summary's pipeline timing: every job's wall time, memory and CPU time (Snakemake
benchmark files) and the machine-speed index of every timed job."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.core import speed_index
from mixedplatoon.core.layout import BATCH_RECORD, MANIFEST, VariantLayout
from mixedplatoon.report.report_format import markdown_table


def speed_indices(results: Path, variants: Sequence[str]) -> list[tuple]:
    """(job, variant, kernel s, speed) of every timed job: the speed index each recorded in its
    manifest (``speed_index``) or, for a Monte Carlo batch, its ``run.json``; the batches of a
    variant are one row, their median."""
    rows, batches = [], {}
    for variant in variants:
        vdir = results / variant
        for path in sorted(vdir.rglob(MANIFEST)):
            index = json.loads(path.read_text()).get("speed_index")
            if index:
                rows.append((path.parent.relative_to(vdir).as_posix(), variant,
                             index["kernel_s"], index["speed"]))
        records = VariantLayout(vdir).safety.batch_file("*", "*", "*", BATCH_RECORD)
        for path in sorted(vdir.glob(str(records.relative_to(vdir)))):
            index = json.loads(path.read_text()).get("timing", {}).get("speed_index")
            if index:
                batches.setdefault(variant, []).append(index["kernel_s"])
    for variant, kernels in batches.items():
        kernel_s = float(np.median(kernels))
        rows.append((f"safety batches ({len(kernels)}, median)", variant, kernel_s,
                     speed_index.REFERENCE_KERNEL_S / kernel_s))
    return rows


def timing_section(results: Path, variants: Sequence[str] | None = None) -> str:
    """Every job's wall time, peak memory and CPU time (Snakemake benchmark files), their sums,
    and the machine-speed index of every timed job."""
    rows = []
    for path in sorted(results.rglob("benchmarks/**/*.tsv")):
        folder = next(p for p in path.parents if p.name == "benchmarks")
        scope = folder.parent.relative_to(results).as_posix() or "(shared)"
        if variants is not None and scope not in (".", *variants):
            continue  # another dataset's results (results/<dataset>/), or not a run variant
        frame = pd.read_csv(path, sep="\t")
        rows.append((path.stem, scope if scope != "." else "(shared)", float(frame["s"].iloc[0]),
                     float(frame["max_rss"].iloc[0]) if "max_rss" in frame else None,
                     float(frame["cpu_time"].iloc[0]) if "cpu_time" in frame else 0.0))
    if not rows:
        return "_No benchmark files found._"
    cost = (f"{len(rows)} jobs; {sum(r[2] for r in rows) / 3600:.3f} job-hours of wall time and "
            f"{sum(r[4] for r in rows) / 3600:.3f} core-hours of CPU time in all (what the same "
            "DAG asks of a cluster, one job per row).")
    speeds = speed_indices(results, variants or [])
    index = ("" if not speeds else
             "\n\nMachine-speed index of every timed job (`mixedplatoon.core.speed_index`: a fixed "
             "Python + numpy kernel timed inside the job; speed 1.0 = the kernel's "
             f"{speed_index.REFERENCE_KERNEL_S} s on the machine the README's numbers come from, "
             "0.25 = four times slower). Divide a job's absolute times by its kernel time to "
             "compare two machines.\n\n"
             + markdown_table(["timed job", "variant", "kernel (s)", "speed"], speeds))
    return cost + index + "\n\n" + markdown_table(
        ["stage", "variant", "wall time (s)", "peak memory (MB)", "CPU time (s)"], rows)
