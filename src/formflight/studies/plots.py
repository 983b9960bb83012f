"""The paper's figures (VII: XY paths; VIII, IX: x(t), y(t)) and comparison plots.

Line styles follow the paper: leader solid, follower dashed, follower reference dotted.
Matplotlib's object API on the Agg canvas (no pyplot), PNG files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..log import LF, FlightLog

COLORS = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]


def _figure(
    figsize: tuple[float, float], rows: int = 1, cols: int = 1, sharey: bool = False
) -> tuple[Figure, Any]:
    """A figure on the Agg canvas and its axes, as ``pyplot.subplots`` gives them, without
    pyplot (its import and its figure registry: nothing to close; the files are the same
    bytes)."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, sharey=sharey, squeeze=True)


def _save(fig: Figure, path: Path) -> None:
    """``tight_layout``, then the PNG at 120 dpi. ``tight_layout`` leaves a placeholder
    layout engine on the figure, for which ``savefig`` draws the whole figure once more
    (with rendering off) before drawing it: removing it saves that pass, about a sixth of
    a figure's time, and the file is the same bytes (``tests/test_plots.py``)."""
    fig.tight_layout()
    fig.set_layout_engine(None)  # None, with the default rcParams: no engine at all
    fig.savefig(path, dpi=120)


def _flight_mask(log: FlightLog) -> np.ndarray:
    m = log.meta
    return (log.t >= m["t_form"]) & (log.t <= m["t_land"])


def _pos(log: FlightLog, k: int, position: str) -> np.ndarray:
    cols = ("x", "y", "z") if position == "true" else ("x_meas", "y_meas", "z_meas")
    return log.data[:, k, LF[cols[0]] : LF[cols[2]] + 1]


def plot_trajectory(log: FlightLog, path: Path, position: str = "true") -> Path:
    """Figure VII: XY paths over the formation phase, with the arena outline."""
    mask = _flight_mask(log)
    fig, ax = _figure((6.4, 6.0))
    ar = log.meta["arena"]
    ax.plot(
        [ar["x"][0], ar["x"][1], ar["x"][1], ar["x"][0], ar["x"][0]],
        [ar["y"][0], ar["y"][0], ar["y"][1], ar["y"][1], ar["y"][0]],
        color="0.6",
        lw=1.0,
        label="arena",
    )
    for k, name in enumerate(log.names):
        p = _pos(log, k, position)[mask]
        c = COLORS[k % len(COLORS)]
        if k == 0:
            ax.plot(
                p[:, 0], p[:, 1], "-", color=c, lw=1.4, label=name if name == "leader" else f"{name} (leader)"
            )
        else:
            ref = log.data[mask, k, LF["x_ref"] : LF["y_ref"] + 1]
            ax.plot(p[:, 0], p[:, 1], "--", color=c, lw=1.4, label=f"{name}")
            ax.plot(ref[:, 0], ref[:, 1], ":", color=c, lw=1.2, label=f"{name} reference")
    ax.plot([0], [0], "k+", ms=10)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Formation flight trajectory (cf. paper Fig. VII)")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, alpha=0.3)
    _save(fig, path)
    return path


def plot_axis(log: FlightLog, axis: str, path: Path, position: str = "true") -> Path:
    """Figures VIII / IX: x(t) or y(t) of every vehicle and each follower's reference."""
    a = {"x": 0, "y": 1}[axis]
    fig, ax = _figure((8.0, 4.0))
    t = log.t
    for k, name in enumerate(log.names):
        c = COLORS[k % len(COLORS)]
        p = _pos(log, k, position)[:, a]
        if k == 0:
            ax.plot(t, p, "-", color=c, lw=1.2, label=name if name == "leader" else f"{name} (leader)")
        else:
            ax.plot(t, p, "--", color=c, lw=1.2, label=name)
            ax.plot(t, log.data[:, k, LF["x_ref"] + a], ":", color=c, lw=1.2, label=f"{name} reference")
    m = log.meta
    for tt, lab in ((m["t_form"], "formation"), (m["t_land"], "land")):
        ax.axvline(tt, color="0.7", lw=0.8)
        ax.text(tt, ax.get_ylim()[1], f" {lab}", va="top", fontsize=7, color="0.4")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"{axis} [m]")
    fig_no = "VIII" if axis == "x" else "IX"
    ax.set_title(f"{axis.upper()} position (cf. paper Fig. {fig_no})")
    ax.legend(loc="lower left", fontsize=8, ncol=2)
    ax.grid(True, alpha=0.3)
    _save(fig, path)
    return path


#: the paper's figures, in order: (file, axis of the x(t)/y(t) plot, or None for the XY paths)
PAPER_FIGURES = (("trajectory.png", None), ("x_position.png", "x"), ("y_position.png", "y"))


def paper_figure(log: FlightLog, out_dir: Path, name: str, axis: str | None, position: str = "true") -> Path:
    """Write one of :data:`PAPER_FIGURES` into ``out_dir``."""
    if axis is None:
        return plot_trajectory(log, out_dir / name, position)
    return plot_axis(log, axis, out_dir / name, position)


def paper_figures(log: FlightLog, out_dir: Path, position: str = "true") -> list[Path]:
    """Write trajectory.png, x_position.png and y_position.png into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return [paper_figure(log, out_dir, name, axis, position) for name, axis in PAPER_FIGURES]


def bar_chart(
    names: list[str], series: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str
) -> Path:
    """Grouped horizontal bars: one panel per metric, mean with std error bars per name."""
    k = len(series)
    fig, axes = _figure((3.6 * k, 0.45 * len(names) + 1.6), 1, k, sharey=True)
    axes = np.atleast_1d(axes)
    y = np.arange(len(names))
    for ax, (label, (mean, std)) in zip(axes, series.items(), strict=True):
        ax.barh(y, mean, xerr=std, color=COLORS[0], alpha=0.8, capsize=2)
        ax.set_title(label, fontsize=9)
        ax.grid(True, axis="x", alpha=0.3)
        if np.all(mean[np.isfinite(mean)] > 0) and np.nanmax(mean) / max(np.nanmin(mean), 1e-12) > 30:
            ax.set_xscale("log")
    axes[0].set_yticks(y)
    axes[0].set_yticklabels(names, fontsize=8)
    axes[0].invert_yaxis()
    fig.suptitle(title, fontsize=10)
    _save(fig, path)
    return path


def spectra_plot(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str) -> Path:
    """Overlaid PSDs (log-log) of the commanded acceleration."""
    fig, ax = _figure((7.0, 4.2))
    for k, (name, (f, p)) in enumerate(curves.items()):
        sel = f > 0
        ax.loglog(f[sel], p[sel], color=COLORS[k % len(COLORS)], lw=1.1, label=name)
    ax.axvspan(1.0, 20.0, color="0.9", zorder=0, label="1-20 Hz band")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD of commanded acceleration [(m/s²)²/Hz]")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path)
    return path


def line_plot(
    x: np.ndarray,
    ys: dict[str, tuple[np.ndarray, np.ndarray]],
    xlabel: str,
    ylabel: str,
    path: Path,
    title: str,
) -> Path:
    """Metric against one swept axis: mean with std band per series."""
    fig, ax = _figure((6.4, 4.0))
    for k, (name, (m, s)) in enumerate(ys.items()):
        c = COLORS[k % len(COLORS)]
        ax.plot(x, m, "o-", color=c, label=name)
        ax.fill_between(x, m - s, m + s, color=c, alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if len(ys) > 1:
        ax.legend(fontsize=8)
    _save(fig, path)
    return path


def heat_map(
    xv: np.ndarray, yv: np.ndarray, z: np.ndarray, xlabel: str, ylabel: str, zlabel: str, path: Path
) -> Path:
    """Metric over two swept axes (z has shape (len(yv), len(xv)))."""
    fig, ax = _figure((6.4, 5.0))
    im = ax.imshow(z, origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(len(xv)))
    ax.set_xticklabels([f"{v:.3g}" for v in xv], fontsize=8)
    ax.set_yticks(range(len(yv)))
    ax.set_yticklabels([f"{v:.3g}" for v in yv], fontsize=8)
    for i in range(z.shape[0]):
        for j in range(z.shape[1]):
            ax.text(j, i, f"{z[i, j]:.3g}", ha="center", va="center", fontsize=7, color="w")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    fig.colorbar(im, ax=ax, label=zlabel)
    _save(fig, path)
    return path
