"""Figures: matplotlib's pyplot on its file-only Agg backend, imported when a figure is drawn (a run that
draws none does not pay for matplotlib), and the one way a figure is written."""

from __future__ import annotations

from pathlib import Path


def pyplot():
    """``matplotlib.pyplot``, with the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path, dpi: int = 120) -> Path:
    """Write ``fig`` to ``path`` and free it; returns ``path``."""
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path
