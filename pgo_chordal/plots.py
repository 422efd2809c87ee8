"""Static figures (PNG) of trajectories and chi2 convergence, for reports and experiments.

Figures are built on ``matplotlib.figure.Figure`` with the Agg canvas: no pyplot state, no
display, safe to call from any thread. Each ``*_figure`` builder returns the figure (for
tests and for callers who add to it); each ``plot_*_png`` builds and writes it at exactly
``size_px = (width, height)`` pixels.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["chi2_figure", "plot_chi2_png", "plot_trajectories_png", "trajectories_figure"]

_DPI = 100


def _new_figure(size_px: tuple[int, int]) -> Figure:
    width, height = size_px
    if width <= 0 or height <= 0:
        raise ValueError(f"size_px must be positive, got {size_px}")
    figure = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
    FigureCanvasAgg(figure)
    return figure


def _save(figure: Figure, path: str | os.PathLike) -> None:
    # No bbox_inches="tight": it would change the pixel size the caller asked for.
    figure.savefig(os.fspath(path), format="png", dpi=_DPI)


def _positions(label: str, t) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"trajectory {label!r}: expected positions (N,3), got {t.shape}")
    return t


def trajectories_figure(
    trajectories: Mapping[str, np.ndarray], title: str = "", size_px: tuple[int, int] = (1200, 600)
) -> Figure:
    """Top view (x, y; equal axes) beside a side view (x, z) of every ``label -> t (N,3)``."""
    if not trajectories:
        raise ValueError("no trajectory to plot")
    figure = _new_figure(size_px)
    top, side = figure.subplots(1, 2)
    for label, t in trajectories.items():
        t = _positions(label, t)
        top.plot(t[:, 0], t[:, 1], linewidth=1.0, label=label)
        side.plot(t[:, 0], t[:, 2], linewidth=1.0, label=label)
    top.set(title="top view", xlabel="x [m]", ylabel="y [m]")
    top.set_aspect("equal", adjustable="datalim")
    side.set(title="side view", xlabel="x [m]", ylabel="z [m]")
    for axes in (top, side):
        axes.grid(True, linewidth=0.5, alpha=0.5)
    top.legend(loc="best", fontsize="small")
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    return figure


def chi2_figure(
    per_iteration: Mapping[str, Sequence[float]], title: str = "", size_px: tuple[int, int] = (800, 500)
) -> Figure:
    """chi2 against iteration (0 = initial guess) on a log y axis, one line per ``label``.

    Values that are not positive (a log axis cannot show them) are masked by matplotlib.
    """
    if not per_iteration:
        raise ValueError("no chi2 series to plot")
    figure = _new_figure(size_px)
    axes = figure.subplots()
    for label, series in per_iteration.items():
        chi2 = np.asarray(series, dtype=float).reshape(-1)
        axes.plot(np.arange(chi2.size), chi2, marker="o", markersize=3, linewidth=1.0, label=label)
    axes.set_yscale("log")
    axes.set(xlabel="iteration", ylabel="chi2")
    axes.grid(True, which="both", linewidth=0.5, alpha=0.5)
    axes.legend(loc="best", fontsize="small")
    if title:
        axes.set_title(title)
    figure.tight_layout()
    return figure


def plot_trajectories_png(
    path: str | os.PathLike,
    trajectories: Mapping[str, np.ndarray],
    title: str = "",
    size_px: tuple[int, int] = (1200, 600),
) -> None:
    """Write :func:`trajectories_figure` to ``path`` (PNG, ``size_px`` pixels)."""
    _save(trajectories_figure(trajectories, title, size_px), path)


def plot_chi2_png(
    path: str | os.PathLike,
    per_iteration: Mapping[str, Sequence[float]],
    title: str = "",
    size_px: tuple[int, int] = (800, 500),
) -> None:
    """Write :func:`chi2_figure` to ``path`` (PNG, ``size_px`` pixels)."""
    _save(chi2_figure(per_iteration, title, size_px), path)
