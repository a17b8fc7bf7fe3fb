"""Every figure fsbench draws, with matplotlib's Agg backend: one style, one way to save.

Each ``*_figure`` function takes plain arrays / tables and returns a ``matplotlib.figure.Figure``
(titled, axes labelled with units, a legend naming the runs, classes or thresholds), so that
tests can inspect a figure before it is saved; :func:`png_bytes` renders one (deterministic
bytes: no timestamp, no version in the file) and closes it. The figures are built with the
object API (``Figure``, not ``pyplot``), so nothing global is touched and no display is needed.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from io import BytesIO
from typing import Final, ParamSpec

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

COLOURS: Final[tuple[str, ...]] = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
                                   "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")
"""Line colours in order (matplotlib's tab10): run i, class i or threshold i."""
STYLE: Final[dict[str, object]] = {"font.size": 9.0, "axes.titlesize": 10.0, "axes.grid": True, "grid.alpha": 0.3,
                                   "legend.fontsize": 8.0, "figure.dpi": 100.0}
DPI: Final[int] = 100
P = ParamSpec("P")


def styled(draw: Callable[P, Figure]) -> Callable[P, Figure]:
    """Run a figure function under :data:`STYLE` (rcParams are read as artists are made)."""
    @functools.wraps(draw)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> Figure:
        import matplotlib as mpl

        with mpl.rc_context(STYLE):
            return draw(*args, **kwargs)
    return wrapper


def colour(i: int) -> str:
    return COLOURS[i % len(COLOURS)]


def new_figure(width_in: float, height_in: float, rows: int = 1, columns: int = 1, *,
               shared: bool = False) -> tuple[Figure, np.ndarray]:
    """A figure of ``rows`` x ``columns`` axes (returned as a 2-D array). ``shared``: one x and
    one y range for all panels, tick labels on the outer ones only, and a fixed layout (the
    constrained layout's text measuring costs about a second on a 10-panel figure)."""
    if not shared:
        fig = Figure(figsize=(width_in, height_in), layout="constrained")
        return fig, fig.subplots(rows, columns, squeeze=False)
    fig = Figure(figsize=(width_in, height_in))
    fig.subplots_adjust(left=0.6 / width_in, right=1 - 0.15 / width_in, bottom=0.5 / height_in,
                        top=1 - 1.0 / height_in, wspace=0.15, hspace=0.3)
    return fig, fig.subplots(rows, columns, squeeze=False, sharex=True, sharey=True)


def png_bytes(fig: Figure) -> bytes:
    """The figure as PNG bytes (the same bytes for the same figure: no metadata that changes)."""
    import matplotlib as mpl

    buf = BytesIO()
    with mpl.rc_context(STYLE):
        fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    fig.clear()
    return buf.getvalue()


def _grid(n: int, max_columns: int) -> tuple[int, int]:
    columns = min(max(n, 1), max_columns)
    return -(-max(n, 1) // columns), columns


def _hide_unused(axes: np.ndarray, used: int) -> None:
    for ax in axes.flat[used:]:
        ax.set_visible(False)


# ---------------------------------------------------------------------------- scores
@styled
def pr_curves_figure(curves: Mapping[tuple[str, float], tuple[np.ndarray, np.ndarray]], classes: Sequence[str],
                     thresholds: Sequence[float], title: str, ap: Mapping[str, float] | None = None) -> Figure:
    """Precision against recall, one panel per class, one line per matching threshold.

    ``curves[(class, threshold)]`` = (recall (R,), precision (R,)); ``ap[class]`` (optional) is
    shown in the panel's title."""
    rows, columns = _grid(len(classes), 5)
    fig, axes = new_figure(2.3 * columns + 0.5, 2.1 * rows + 1.3, rows, columns, shared=True)
    ticks = [0.0, 0.5, 1.0]
    for k, name in enumerate(classes):
        ax: Axes = axes.flat[k]
        for t, th in enumerate(thresholds):
            recall, precision = curves[(name, th)]
            ax.plot(recall, precision, color=colour(t), lw=1.4, label=f"{th:g} m")
        ax.set_title(name if ap is None else f"{name} (AP {ap[name]:.3f})")
    axes[0, 0].set(xlim=(0, 1), ylim=(0, 1.02), xticks=ticks, yticks=ticks, xticklabels=["0", "0.5", "1"])
    for k in range(len(classes)):  # the lowest panel of each column carries its x labels
        ax = axes.flat[k]
        if k + columns >= len(classes):
            ax.xaxis.set_tick_params(labelbottom=True)
            ax.set_xlabel("recall")
    for ax in axes[:, 0]:
        ax.set_ylabel("precision")
    _hide_unused(axes, len(classes))
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, title="match threshold", loc="upper right", ncols=len(thresholds),
               bbox_to_anchor=(1 - 0.15 / fig.get_figwidth(), 1 - 0.3 / fig.get_figheight()))
    fig.suptitle(title, x=0.6 / fig.get_figwidth(), y=1 - 0.2 / fig.get_figheight(), ha="left", va="top")
    return fig


@styled
def horizons_figure(horizons_s: Sequence[float], series: Mapping[str, Mapping[str, np.ndarray]],
                    title: str) -> Figure:
    """minADE (left) and minFDE (right) against the horizon, one line per run.

    ``series[run]`` = {"ade": (H,), "fde": (H,)} metres at ``horizons_s`` (NaN: not scored)."""
    fig, axes = new_figure(9.0, 3.6, 1, 2)
    for ax, key, label in ((axes[0, 0], "ade", "minADE"), (axes[0, 1], "fde", "minFDE")):
        for i, (run, values) in enumerate(series.items()):
            ax.plot(horizons_s, values[key], marker="o", ms=3, color=colour(i), label=run)
        ax.set(xlabel="horizon (s)", ylabel=f"{label} (m)", title=f"{label} against the horizon")
        ax.set_ylim(bottom=0)
    axes[0, 0].legend(title="run")
    fig.suptitle(title)
    return fig


@styled
def epa_curve_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], profile_gate: float, title: str) -> Figure:
    """EPA against the score gate, one line per run, the profile's gate as a dashed line and
    each run's best gate as a dot. ``curves[run]`` = (gates (G,), EPA (G,))."""
    fig, axes = new_figure(6.0, 3.8)
    ax: Axes = axes[0, 0]
    for i, (run, (gates, epa)) in enumerate(curves.items()):
        ax.plot(gates, epa, color=colour(i), lw=1.4, label=run)
        if np.isfinite(epa).any():
            b = int(np.nanargmax(epa))
            ax.plot(gates[b], epa[b], "o", color=colour(i), ms=5)
    ax.axvline(profile_gate, color="0.3", ls="--", lw=1, label=f"profile gate {profile_gate:g}")
    ax.set(xlabel="score gate (detection score, unitless)", ylabel="EPA", xlim=(0, 1), title=title)
    ax.legend(title="run (dot: best gate)")
    return fig


# ---------------------------------------------------------------------------- anchors, training
@styled
def anchors_figure(groups: Mapping[str, np.ndarray], counts: Mapping[str, np.ndarray], title: str) -> Figure:
    """Each class group's anchors (M, T, 2) in the agent frame (x along the heading, y to its
    left, metres, equal scales), one panel per group, the legend giving each mode's trajectory
    count ``counts[group]`` (M,)."""
    rows, columns = _grid(len(groups), 4)
    fig, axes = new_figure(3.8 * columns, 3.6 * rows + 0.4, rows, columns)
    for k, (name, anchors) in enumerate(groups.items()):
        ax: Axes = axes.flat[k]
        ax.plot([0], [0], marker=">", color="0.2", ms=8, ls="none", label="agent at t0")
        for m, (traj, n) in enumerate(zip(anchors, counts[name])):
            path = np.vstack([[0.0, 0.0], traj])
            ax.plot(path[:, 0], path[:, 1], color=colour(m), lw=1.4, marker="o", ms=3, markevery=[-1],
                    label=f"mode {m}: {int(n)}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set(xlabel="x along heading (m)", ylabel="y to the left (m)",
               title=f"{name}: {int(np.sum(counts[name]))} trajectories")
        ax.legend(title="trajectories per mode (dot: end)", loc="upper center", bbox_to_anchor=(0.5, -0.18), ncols=2)
    _hide_unused(axes, len(groups))
    fig.suptitle(title)
    return fig


@styled
def loss_figure(step: np.ndarray, losses: Mapping[str, np.ndarray], title: str) -> Figure:
    """Training losses (unitless) against the optimiser step, one line per loss term."""
    fig, axes = new_figure(6.0, 3.8)
    ax: Axes = axes[0, 0]
    for i, (name, values) in enumerate(losses.items()):
        ax.plot(step, values, color=colour(i), lw=1.2, label=name)
    ax.set(xlabel="optimiser step", ylabel="loss (unitless)", title=title)
    ax.legend(title="loss term")
    return fig
