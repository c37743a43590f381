"""How the summary (:mod:`mixedplatoon.report.summary`) writes numbers and tables, and reads
artifacts.

The relative difference is ``(pipeline - paper) / paper``; a missing artifact is a note, not
an error, so one stage that has not run never withholds the rest of the summary.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from mixedplatoon.core import artifacts


def fmt(value: Any) -> str:
    """A table number: 4 decimals, 1 when large, scientific when small; empty when missing."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, (int,)) or (float(value).is_integer() and abs(value) >= 1000):
        return f"{int(value)}"
    if abs(value) >= 1000:
        return f"{value:.1f}"
    if abs(value) >= 0.01 or value == 0:
        return f"{value:.4f}"
    return f"{value:.3e}"


def rel_diff(value: float | None, paper: float | None) -> str:
    """``(value - paper) / paper`` in percent, or empty when either is missing."""
    if value is None or paper is None or paper == 0 or math.isnan(value):
        return ""
    return f"{100.0 * (value - paper) / abs(paper):+.1f} %"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A Markdown table: strings as they are, every other cell through :func:`fmt`."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(c) if not isinstance(c, str) else c for c in row) + " |"
              for row in rows]
    return "\n".join(lines)


def read_json(path: Path) -> dict | None:
    """The JSON artifact at ``path``, or None when the stage has not written it (an unreadable
    one is an :class:`~mixedplatoon.core.artifacts.ArtifactError` naming it)."""
    return artifacts.read_json(path, "artifact", "its stage") if path.is_file() else None


def read_csv(path: Path) -> pd.DataFrame | None:
    """The table at ``path``, or None when the stage has not written it (an unreadable one is
    an :class:`~mixedplatoon.core.artifacts.ArtifactError` naming it)."""
    return artifacts.read_csv(path, "table", "its stage") if path.is_file() else None


def missing(path: Path) -> str:
    """The note a section shows in place of an artifact that is not there."""
    return f"_{path} is missing: the stage has not run._"
