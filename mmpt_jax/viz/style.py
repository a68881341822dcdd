"""The pictures' look: resolution, matplotlib style, the paper's colour code
(Fig. 4) with one colour per robot, and the one way a figure is made
(:func:`new_figure`) and written (:func:`save_figure`, atomically)."""

from __future__ import annotations

from pathlib import Path

import matplotlib
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mmpt_jax.common.atomic import atomic_path

DPI = 150
STYLE = {
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.5,
    "lines.linewidth": 1.2,
    "savefig.dpi": DPI,
}
# The paper's colour code (Fig. 4): pink static obstacles, black dynamic ones
# with green tracks, red DVBs, a blue payload; robots get one colour each.
C_STATIC, C_DYN, C_TRACK = "#e377c2", "0.15", "#2ca02c"
C_DVB, C_PAYLOAD, C_TARGET, C_ARM, C_REGION = "#d62728", "#1f77b4", "black", "black", "#f7b6d2"
ROBOT_CMAP = "tab10"
C_PHASE = {"τ1": "#fdf2da", "τ2": "#e6eff9", "τ3": "#e7f4e2"}  # background tints of τ1–τ3
C_BAND = "0.6"  # the paper's joint-speed band
C_LIMIT = "0.4"  # limit lines of the time series


def robot_colours(n: int) -> list:
    """One fixed colour per robot, the same in every picture."""
    cmap = matplotlib.colormaps[ROBOT_CMAP]
    return [cmap(i % 10) for i in range(n)]


def new_figure(figsize) -> Figure:
    """A figure of ``figsize`` inches at :data:`DPI`, constrained layout, on the
    Agg canvas (no display, no pyplot state)."""
    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path, metadata: dict | None = None) -> Path:
    """Write ``fig`` to ``path`` atomically, in the format its suffix names (PNG
    without one), at :data:`DPI`; ``metadata`` goes to ``Figure.savefig``
    (``None``: matplotlib's own)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=Path(path).suffix.lstrip(".") or "png", dpi=DPI, metadata=metadata)
    return Path(path)
