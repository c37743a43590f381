"""Figure helpers shared by the stages: a headless backend and atomic PNG + PDF output."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from mixedplatoon.provenance import atomic_outputs


def save_figure(fig: plt.Figure, stem: str | Path) -> list[Path]:
    """Save ``fig`` as ``<stem>.png`` (150 dpi) and ``<stem>.pdf``; close it; return the paths."""
    stem = Path(stem)
    paths = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    with atomic_outputs(*paths) as temps:
        for tmp, final in zip(temps, paths):
            fig.savefig(tmp, format=final.suffix[1:], dpi=150, bbox_inches="tight")
    plt.close(fig)
    return paths


def subplots(nrows: int, ncols: int = 1, **kwargs):
    """``plt.subplots`` with the project's default size per panel."""
    kwargs.setdefault("figsize", (7.0 * ncols, 2.6 * nrows))
    kwargs.setdefault("squeeze", False)
    return plt.subplots(nrows, ncols, **kwargs)
