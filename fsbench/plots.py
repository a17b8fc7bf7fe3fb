"""Every figure fsbench draws, with matplotlib's Agg backend: one style, one way to save.

Each ``*_figure`` function takes plain arrays / tables and returns a ``matplotlib.figure.Figure``
(titled, axes labelled with units, a legend naming the runs, classes or thresholds), so that
tests can inspect a figure before it is saved; :func:`png_bytes` renders one (deterministic
bytes: no timestamp, no version in the file) and closes it. The figures are built with the
object API (``Figure``, not ``pyplot``), so nothing global is touched and no display is needed.
:class:`BevPlot` (``fsbench render``'s bird's-eye view) is the one figure that is kept and
redrawn: frame after frame only the data of its collections change.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from io import BytesIO
from typing import Any, Final, ParamSpec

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
    constrained layout measures every text, which is slow on a figure of many panels)."""
    if not shared:
        fig = Figure(figsize=(width_in, height_in), layout="constrained")
        return fig, fig.subplots(rows, columns, squeeze=False)
    fig = Figure(figsize=(width_in, height_in))
    fig.subplots_adjust(left=0.6 / width_in, right=1 - 0.15 / width_in, bottom=0.5 / height_in,
                        top=1 - 1.0 / height_in, wspace=0.15, hspace=0.3)
    return fig, fig.subplots(rows, columns, squeeze=False, sharex=True, sharey=True)


def png_bytes(fig: Figure, *, dpi: int = DPI, keep: bool = False) -> bytes:
    """The figure as PNG bytes (the same bytes for the same figure: no metadata that changes).
    The figure is cleared afterwards unless ``keep`` (a figure reused frame after frame)."""
    import matplotlib as mpl

    buf = BytesIO()
    with mpl.rc_context(STYLE):
        fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    if not keep:
        fig.clear()
    return buf.getvalue()


def gif_bytes(frames: Sequence[bytes], frame_s: float) -> bytes:
    """An animated GIF (looping forever) of PNG frames (from :func:`png_bytes`), ``frame_s``
    seconds each. Each frame gets its own 256-colour palette (fast octree, no dithering: a third
    of median cut's time), so the same frames give the same bytes."""
    from PIL import Image

    images = [Image.open(BytesIO(png)).convert("RGB").quantize(256, method=Image.Quantize.FASTOCTREE,
                                                                dither=Image.Dither.NONE) for png in frames]
    buf = BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=round(frame_s * 1000),
                   loop=0, optimize=False)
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
    if series:
        axes[0, 0].legend(title="run")
    else:
        axes[0, 0].text(0.5, 0.5, "no run with forecasts", ha="center", va="center", transform=axes[0, 0].transAxes)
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


@styled
def tracking_curves_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                           amota: Mapping[str, float], title: str) -> Figure:
    """MOTAR (left) and MOTP (right) against the hypothetical recall of each threshold, one line
    per class (the devkit's recall-metric curves); AMOTA and AMOTP average them over the recalls.

    ``curves[class]`` = (recall_hypo (K,), MOTAR (K,), MOTP (K,) m), NaN where a recall is not
    reached (a gap); ``amota[class]`` is shown in the legend."""
    fig, axes = new_figure(10.0, 4.0, 1, 2)
    drawn = 0
    for i, (name, (recall, motar, motp)) in enumerate(curves.items()):
        if np.all(np.isnan(recall)):
            continue
        label = f"{name} (AMOTA {amota[name]:.3f})"
        axes[0, 0].plot(recall, motar, marker="o", ms=2.5, lw=1.3, color=colour(i), label=label)
        axes[0, 1].plot(recall, motp, marker="o", ms=2.5, lw=1.3, color=colour(i), label=label)
        drawn += 1
    axes[0, 0].set(xlabel="recall (hypothetical, of the score threshold)", ylabel="MOTAR", xlim=(0, 1.02),
                   ylim=(0, 1.02), title="MOTAR against recall")
    axes[0, 1].set(xlabel="recall (hypothetical, of the score threshold)", ylabel="MOTP (m)", xlim=(0, 1.02),
                   title="MOTP against recall")
    axes[0, 1].set_ylim(bottom=0)
    if drawn:
        axes[0, 0].legend(title="class", fontsize="small")
    else:
        axes[0, 0].text(0.5, 0.5, "no class reaches the minimum recall", ha="center", va="center",
                        transform=axes[0, 0].transAxes)
    fig.suptitle(title)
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


# ---------------------------------------------------------------------------- bird's-eye view (fsbench render)
MODE_ALPHA_MIN: Final[float] = 0.15
SCORE_ALPHA_MIN: Final[float] = 0.3
EGO_SIZE_M: Final[tuple[float, float]] = (4.5, 1.9)
"""Length and width of the ego box drawn at the origin (about a nuScenes Renault Zoe)."""
_MATCHED, _MISSED, _FALSE_POSITIVE = "#00a000", "#d000d0", "#e00000"
_GT_RGBA, _GT_OTHER_RGBA = (0.0, 0.0, 0.0, 1.0), (0.55, 0.55, 0.55, 1.0)
_EMPTY_POLYS, _EMPTY_LINES, _EMPTY_POINTS = np.zeros((0, 4, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2))


def mode_alpha(prob: np.ndarray) -> np.ndarray:
    """Line opacity (P, M) of each forecast mode: a = a0 + (1 - a0) p, p = prob / sum_m prob
    (uniform when a box's probabilities sum to 0), a0 = :data:`MODE_ALPHA_MIN`."""
    total = prob.sum(axis=1, keepdims=True)
    p = np.where(total > 0, prob / np.where(total > 0, total, 1.0), 1.0 / max(prob.shape[1], 1))
    return MODE_ALPHA_MIN + (1.0 - MODE_ALPHA_MIN) * p


def score_alpha(score: np.ndarray) -> np.ndarray:
    """Outline opacity (P,) of each predicted box: a = a0 + (1 - a0) clip(score, 0, 1),
    a0 = :data:`SCORE_ALPHA_MIN`."""
    return SCORE_ALPHA_MIN + (1.0 - SCORE_ALPHA_MIN) * np.clip(score, 0.0, 1.0)


def class_rgba(cls: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """RGBA (N, 4) of class indices (N,) (:func:`colour` of the index) with opacities (N,)."""
    from matplotlib.colors import to_rgba_array

    rgba = to_rgba_array(COLOURS)[np.asarray(cls, dtype=np.int64) % len(COLOURS)]
    rgba[:, 3] = alpha
    return rgba


def heading_ticks(corners: np.ndarray) -> np.ndarray:
    """(N, 2, 2) a segment from each box's centre to the middle of its front edge; ``corners``
    (N, 4, 2) front-left, front-right, rear-right, rear-left (:func:`fsbench.geometry.box_corners_2d`)."""
    return np.stack([corners.mean(axis=1), 0.5 * (corners[:, 0] + corners[:, 1])], axis=1)


def scale_bar_m(range_m: float) -> float:
    """A round length (1, 2 or 5 x 10^k m) near a fifth of the half window ``range_m``."""
    target = range_m / 5.0
    base = 10.0 ** np.floor(np.log10(target))
    return float(max(s * base for s in (1.0, 2.0, 5.0) if s * base <= target))


@dataclasses.dataclass(frozen=True)
class BevFrame:
    """One sample from above, in its ego frame (x forward, y left, metres), as plain arrays.

    G ground-truth boxes, P predicted boxes, M modes, T future steps. Polylines start at the box
    centre (T + 1 points; steps without a valid position repeat the last valid one). ``matched``,
    ``false_positive``, ``missed`` and ``links`` are None when the run was not scored."""

    title: str
    gt_corners: np.ndarray  # (G, 4, 2) front-left, front-right, rear-right, rear-left
    gt_evaluated: np.ndarray  # (G,) bool
    gt_future: np.ndarray  # (G, T + 1, 2)
    pred_corners: np.ndarray  # (P, 4, 2)
    pred_class: np.ndarray  # (P,) index into the class names (and the colours)
    pred_score: np.ndarray  # (P,)
    modes: np.ndarray | None = None  # (P, M, T + 1, 2)
    mode_prob: np.ndarray | None = None  # (P, M)
    lane_quads: np.ndarray | None = None  # (L, 4, 2) pieces of lane surface
    lane_lines: np.ndarray | None = None  # (L, 2, 2) centre-line segments
    matched: np.ndarray | None = None  # (P,) bool: a true positive at the TP threshold
    false_positive: np.ndarray | None = None  # (P,) bool
    missed: np.ndarray | None = None  # (G,) bool: evaluated ground truth that nothing matched
    links: np.ndarray | None = None  # (K, 2, 2) matched prediction centre -> its ground truth's centre


class BevPlot:
    """A bird's-eye-view figure drawn once and updated frame by frame (:meth:`draw`): every box,
    future, mode and mark is a point of a few collections whose data are replaced, so a scene's
    frames reuse one figure. ``class_names`` name the class indices (colours :func:`colour` of
    the index); ``classes_shown`` (indices) get a legend entry; ``range_m``: half the window."""

    WIDTH_IN: Final[float] = 10.2
    HEIGHT_IN: Final[float] = 7.4
    AXES_IN: Final[tuple[float, float, float]] = (0.75, 0.6, 6.0)  # left, bottom, side of the square axes

    def __init__(self, class_names: Sequence[str], classes_shown: Sequence[int], range_m: float, *,
                 lanes: bool = True, marks: bool = True, modes: bool = True, dpi: int = DPI) -> None:
        import matplotlib as mpl
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        self._dynamic: list[Any] = []  # what changes per frame (and what lies above it), redrawn by :meth:`png`
        self._background: tuple[tuple[int, int], Any] | None = None
        with mpl.rc_context(STYLE):
            self._build(class_names, classes_shown, range_m, lanes, marks, modes, dpi)
        FigureCanvasAgg(self.figure)

    def _build(self, class_names: Sequence[str], classes_shown: Sequence[int], range_m: float, lanes: bool,
               marks: bool, modes: bool, dpi: int) -> None:
        from matplotlib.collections import LineCollection, PolyCollection
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch, Polygon
        from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

        w, h = self.WIDTH_IN, self.HEIGHT_IN
        left, bottom, side = self.AXES_IN
        self.figure = fig = Figure(figsize=(w, h), dpi=dpi)
        self.ax = ax = fig.add_axes((left / w, bottom / h, side / w, side / h))
        ax.set(xlim=(-range_m, range_m), ylim=(-range_m, range_m), xlabel="x forward (m)", ylabel="y left (m)")
        ax.set_aspect("equal", adjustable="box")
        ax.set_axisbelow(True)  # the grid under the lanes (as the blitted frames draw it)
        self.title = ax.set_title(" ", loc="left")

        def polys(gid: str, z: float, **kw: Any) -> PolyCollection:
            c = PolyCollection(_EMPTY_POLYS, zorder=z, **kw)
            c.set_gid(gid)
            self._dynamic.append(c)
            return ax.add_collection(c)

        def lines(gid: str, z: float, **kw: Any) -> LineCollection:
            c = LineCollection(_EMPTY_LINES, zorder=z, **kw)
            c.set_gid(gid)
            self._dynamic.append(c)
            return ax.add_collection(c)

        def points(gid: str, z: float, **kw: Any) -> Any:
            c = ax.scatter(_EMPTY_POINTS[:, 0], _EMPTY_POINTS[:, 1], zorder=z, **kw)
            c.set_gid(gid)
            self._dynamic.append(c)
            return c

        self.lane_quads = polys("lane-surface", 0.6, facecolors="0.91", edgecolors="none")
        self.lane_lines = lines("lane-centre-lines", 0.7, colors="0.72", linewidths=0.6, linestyles=(0, (4, 4)))
        self.gt_future = lines("gt-futures", 2.0, colors="black", linewidths=0.9, linestyles=(0, (3, 2)), alpha=0.8)
        self.modes = lines("forecast-modes", 3.0, linewidths=1.1)
        self.mode_ends = points("forecast-mode-ends", 3.1, s=5, linewidths=0)
        self.pred = polys("pred-boxes", 4.0, linewidths=1.2)
        self.pred_heading = lines("pred-headings", 4.1, linewidths=0.9)
        self.gt = polys("gt-boxes", 5.0, facecolors="none", edgecolors=[_GT_RGBA], linewidths=1.2)
        self.gt_other = polys("gt-boxes-not-evaluated", 4.9, facecolors="none", edgecolors=[_GT_OTHER_RGBA],
                              linewidths=0.9, linestyles=":")
        self.gt_heading = lines("gt-headings", 5.1, linewidths=0.8)
        self.links = lines("match-links", 6.0, colors=_MATCHED, linewidths=1.0)
        self.tp = points("matched", 6.1, s=70, marker="o", facecolors="none", edgecolors=_MATCHED, linewidths=1.3)
        self.fp = points("false-positives", 6.1, s=55, marker="x", color=_FALSE_POSITIVE, linewidths=1.6)
        self.miss = points("missed", 6.1, s=110, marker="s", facecolors="none", edgecolors=_MISSED, linewidths=1.5)
        length, width = EGO_SIZE_M
        ego = np.array([[length / 2, width / 2], [length / 2 + 0.8, 0.0], [length / 2, -width / 2],
                        [-length / 2, -width / 2], [-length / 2, width / 2]])
        self._dynamic.append(ax.add_patch(Polygon(ego, closed=True, facecolor="0.25", edgecolor="black", zorder=5.5,
                                                  gid="ego")))
        bar = scale_bar_m(range_m)
        self._dynamic.append(ax.add_artist(AnchoredSizeBar(
            ax.transData, bar, f"{bar:g} m", "lower left", pad=0.4, borderpad=0.6, sep=3, frameon=True,
            size_vertical=range_m / 200, color="black", zorder=7.0)))
        self._dynamic += list(ax.spines.values())  # (above the lanes, which cover the frame's edge)
        self._dynamic.sort(key=lambda a: a.get_zorder())
        self._dynamic.append(self.title)

        what: list[tuple[Any, str]] = [
            (Patch(facecolor="0.25", edgecolor="black"), "ego vehicle (origin)"),
            (Line2D([], [], color="black", lw=1.2), "ground truth, evaluated"),
            (Line2D([], [], color="0.55", lw=0.9, ls=":"), "ground truth, not evaluated"),
            (Line2D([], [], color="black", lw=0.9, ls=(0, (3, 2))), "ground-truth future"),
        ]
        if modes:
            what.append((Line2D([], [], color="0.3", lw=1.1, marker="o", ms=2.5, markevery=[-1]),
                         "forecast mode (opacity: probability x score)"))
        if lanes:
            what.append((Patch(facecolor="0.91", edgecolor="0.72", ls="--"), "lane"))
        if marks:
            what += [
                (Line2D([], [], ls="none", marker="o", mfc="none", mec=_MATCHED, ms=8, mew=1.3),
                 "matched (true positive)"),
                (Line2D([], [], ls="none", marker="s", mfc="none", mec=_MISSED, ms=9, mew=1.5),
                 "missed ground truth"),
                (Line2D([], [], ls="none", marker="x", color=_FALSE_POSITIVE, ms=7, mew=1.6), "false positive"),
            ]
        x0 = (left + side + 0.25) / w
        legend = fig.legend([a for a, _ in what], [t for _, t in what], loc="upper left", title="drawn",
                            bbox_to_anchor=(x0, (bottom + side) / h), alignment="left")
        legend.set_gid("legend-drawn")
        shown = [(Patch(facecolor=colour(i), edgecolor=colour(i), alpha=0.6), class_names[i]) for i in classes_shown]
        if shown:
            legend = fig.legend([a for a, _ in shown], [t for _, t in shown], loc="lower left",
                                title="run boxes by class\n(opacity: score)", bbox_to_anchor=(x0, bottom / h),
                                alignment="left")
            legend.set_gid("legend-classes")

    def draw(self, frame: BevFrame) -> Figure:
        """Replace the drawn data by ``frame``'s; returns the figure (save it with :func:`png_bytes` and ``keep``)."""
        import matplotlib as mpl

        with mpl.rc_context(STYLE):
            return self._draw(frame)

    def png(self, frame: BevFrame) -> bytes:
        """``frame`` drawn, as PNG bytes (deterministic). Faster than :func:`png_bytes` of
        :meth:`draw`'s figure, which it equals up to encoding: what does not change between frames
        (axes, ticks, legends) is rendered once and restored, and only the frame's artists are drawn
        over it (matplotlib's blitting)."""
        import matplotlib as mpl
        from PIL import Image

        with mpl.rc_context(STYLE):
            self._draw(frame)
            canvas, size = self.figure.canvas, self.figure.canvas.get_width_height()
            for a in self._dynamic:
                a.set_animated(True)
            try:
                if self._background is None or self._background[0] != size:
                    canvas.draw()  # everything that is not animated
                    self._background = (size, canvas.copy_from_bbox(self.figure.bbox))
                canvas.restore_region(self._background[1])
                for a in self._dynamic:
                    self.figure.draw_artist(a)
                image = Image.frombuffer("RGBA", size, canvas.buffer_rgba(), "raw", "RGBA", 0, 1).convert("RGB")
            finally:
                for a in self._dynamic:
                    a.set_animated(False)
        buf = BytesIO()
        image.save(buf, format="PNG", compress_level=3)  # (6, the default, costs 60 % more for 4 % less)
        return buf.getvalue()

    def _draw(self, frame: BevFrame) -> Figure:
        self.ax.set_title(frame.title, loc="left")
        lanes = frame.lane_quads is not None and frame.lane_lines is not None
        self.lane_quads.set_verts(frame.lane_quads if lanes else _EMPTY_POLYS)
        self.lane_lines.set_segments(frame.lane_lines if lanes else _EMPTY_LINES)

        ev = np.asarray(frame.gt_evaluated, dtype=bool)
        self.gt.set_verts(frame.gt_corners[ev])
        self.gt_other.set_verts(frame.gt_corners[~ev])
        self.gt_heading.set_segments(heading_ticks(frame.gt_corners))
        self.gt_heading.set_color(np.where(ev[:, None], _GT_RGBA, _GT_OTHER_RGBA))
        self.gt_future.set_segments(frame.gt_future)

        edge = class_rgba(frame.pred_class, score_alpha(frame.pred_score))
        face = edge.copy()
        face[:, 3] *= 0.25
        self.pred.set_verts(frame.pred_corners)
        self.pred.set_edgecolor(edge)
        self.pred.set_facecolor(face)
        self.pred_heading.set_segments(heading_ticks(frame.pred_corners))
        self.pred_heading.set_color(edge)

        if frame.modes is not None and frame.mode_prob is not None and len(frame.modes):
            p, m = frame.mode_prob.shape
            alpha = mode_alpha(frame.mode_prob) * score_alpha(frame.pred_score)[:, None]  # (faint for faint boxes)
            rgba = class_rgba(np.repeat(frame.pred_class, m), alpha.reshape(-1))
            self.modes.set_segments(frame.modes.reshape(p * m, -1, 2))
            self.modes.set_color(rgba)
            self.mode_ends.set_offsets(frame.modes[:, :, -1, :].reshape(-1, 2))
            self.mode_ends.set_color(rgba)
        else:
            self.modes.set_segments(_EMPTY_LINES)
            self.mode_ends.set_offsets(_EMPTY_POINTS)

        centres = frame.pred_corners.mean(axis=1) if len(frame.pred_corners) else _EMPTY_POINTS
        gt_centres = frame.gt_corners.mean(axis=1) if len(frame.gt_corners) else _EMPTY_POINTS
        scored = frame.matched is not None and frame.false_positive is not None and frame.missed is not None
        self.tp.set_offsets(centres[frame.matched] if scored else _EMPTY_POINTS)
        self.fp.set_offsets(centres[frame.false_positive] if scored else _EMPTY_POINTS)
        self.miss.set_offsets(gt_centres[frame.missed] if scored else _EMPTY_POINTS)
        self.links.set_segments(frame.links if scored and frame.links is not None else _EMPTY_LINES)
        return self.figure


@styled
def bev_figure(frame: BevFrame, class_names: Sequence[str], range_m: float, *, lanes: bool = True,
               marks: bool = True) -> Figure:
    """One bird's-eye view (:class:`BevPlot` drawn once), legend classes: those of ``frame``'s boxes."""
    shown = sorted(set(np.asarray(frame.pred_class, dtype=np.int64).tolist()))
    plot = BevPlot(class_names, shown, range_m, lanes=lanes, marks=marks, modes=frame.modes is not None)
    return plot.draw(frame)
