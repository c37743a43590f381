"""Figure helpers shared by the stages: a headless backend and atomic PNG + PDF output."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.transforms import Bbox

from mixedplatoon.core.provenance import atomic_outputs

#: Resolution of the PNG files (dots per inch).
PNG_DPI = 150


def tight_bbox_inches(fig: plt.Figure, dpi: float = PNG_DPI) -> Bbox:
    """The bounding box (inches) that ``savefig(..., bbox_inches="tight")`` finds for a PNG
    of ``fig`` at ``dpi``: the figure's tight box, padded by ``savefig.pad_inches``.

    Found once, from one draw without rendering, so the PNG and the PDF share it instead of
    each drawing the figure an extra time to find it.
    """
    original = fig.dpi
    fig.dpi = dpi
    try:
        fig.draw_without_rendering()
        bbox = fig.get_tightbbox(fig.canvas.get_renderer())
    finally:
        fig.dpi = original
    pad = matplotlib.rcParams["savefig.pad_inches"]
    return bbox.padded(pad, pad)


def save_figure(fig: plt.Figure, stem: str | Path) -> list[Path]:
    """Save ``fig`` as ``<stem>.png`` (:data:`PNG_DPI`) and ``<stem>.pdf``, both cropped to
    :func:`tight_bbox_inches`; close it; return the paths."""
    stem = Path(stem)
    paths = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    bbox = tight_bbox_inches(fig)
    with atomic_outputs(*paths) as temps:
        for tmp, final in zip(temps, paths):
            fig.savefig(tmp, format=final.suffix[1:], dpi=PNG_DPI, bbox_inches=bbox)
    plt.close(fig)
    return paths


def subplots(nrows: int, ncols: int = 1, **kwargs):
    """``plt.subplots`` with the project's default size per panel."""
    kwargs.setdefault("figsize", (7.0 * ncols, 2.6 * nrows))
    kwargs.setdefault("squeeze", False)
    return plt.subplots(nrows, ncols, **kwargs)
