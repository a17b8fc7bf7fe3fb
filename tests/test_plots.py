"""Every figure is inspected before it is saved: its title, its axis labels (with units) and the
legend entries naming the runs / classes / thresholds."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from fsbench import plots


def _visible_axes(fig: Figure) -> list:
    return [ax for ax in fig.axes if ax.get_visible()]


def _legend_texts(fig: Figure) -> list[str]:
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    return [t.get_text() for lg in legends for t in lg.get_texts()]


def test_pr_curves_figure() -> None:
    r = np.linspace(0, 1, 101)
    classes, ths = ("car", "bus", "pedestrian"), (0.5, 1.0, 2.0, 4.0)
    curves = {(c, t): (r, 1 - r * t / 4) for c in classes for t in ths}
    fig = plots.pr_curves_figure(curves, classes, ths, "Detection precision-recall (run a)",
                                 ap={"car": 0.5, "bus": 0.25, "pedestrian": 0.125})
    assert fig._suptitle.get_text() == "Detection precision-recall (run a)"
    axes = _visible_axes(fig)
    assert [ax.get_title() for ax in axes] == ["car (AP 0.500)", "bus (AP 0.250)", "pedestrian (AP 0.125)"]
    assert axes[0].get_ylabel() == "precision" and all(ax.get_xlabel() == "recall" for ax in axes)
    assert _legend_texts(fig) == ["0.5 m", "1 m", "2 m", "4 m"]
    assert [len(ax.lines) for ax in axes] == [4, 4, 4]
    np.testing.assert_array_equal(axes[1].lines[2].get_ydata(), 1 - r * 2 / 4)
    png = plots.png_bytes(fig)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_png_bytes_deterministic() -> None:
    r = np.linspace(0, 1, 11)
    make = lambda: plots.pr_curves_figure({("car", 2.0): (r, r)}, ("car",), (2.0,), "t")
    assert plots.png_bytes(make()) == plots.png_bytes(make())


def test_horizons_figure() -> None:
    series = {"baseline": {"ade": np.array([0.5, 1.0, 1.5]), "fde": np.array([1.0, 2.0, 3.0])},
              "anchors": {"ade": np.array([0.4, 0.8, np.nan]), "fde": np.array([0.9, 1.5, np.nan])}}
    fig = plots.horizons_figure([1.0, 2.0, 3.0], series, "Forecast error against the horizon")
    left, right = fig.axes
    assert (left.get_xlabel(), left.get_ylabel()) == ("horizon (s)", "minADE (m)")
    assert (right.get_xlabel(), right.get_ylabel()) == ("horizon (s)", "minFDE (m)")
    assert left.get_title() == "minADE against the horizon" and fig._suptitle.get_text().startswith("Forecast")
    assert _legend_texts(fig) == ["baseline", "anchors"]
    np.testing.assert_array_equal(right.lines[0].get_ydata(), [1.0, 2.0, 3.0])


def test_horizons_figure_without_forecasts() -> None:
    fig = plots.horizons_figure([1.0, 2.0], {}, "Forecast error against the horizon")
    assert fig.axes[0].get_legend() is None and fig.axes[0].texts[0].get_text() == "no run with forecasts"


def test_epa_curve_figure() -> None:
    gates = np.linspace(0, 1, 11)
    fig = plots.epa_curve_figure({"a": (gates, 0.5 - (gates - 0.3) ** 2), "b": (gates, np.full(11, np.nan))}, 0.35,
                                 "EPA against the score gate")
    (ax,) = fig.axes
    assert ax.get_title() == "EPA against the score gate"
    assert ax.get_xlabel().startswith("score gate") and ax.get_ylabel() == "EPA"
    assert _legend_texts(fig) == ["a", "b", "profile gate 0.35"]
    best = [ln for ln in ax.lines if ln.get_marker() == "o"]
    assert len(best) == 1 and best[0].get_xdata()[0] == gates[3]  # the best gate of run a; run b has none


def test_anchors_figure() -> None:
    t = np.arange(1, 13)[:, None] * np.array([1.0, 0.0])
    groups = {"vehicle": np.stack([t, 2 * t]), "pedestrian": np.stack([0.5 * t, 0.2 * t])}
    counts = {"vehicle": np.array([30, 10]), "pedestrian": np.array([5, 1])}
    fig = plots.anchors_figure(groups, counts, "Forecast anchors")
    axes = _visible_axes(fig)
    assert [ax.get_title() for ax in axes] == ["vehicle: 40 trajectories", "pedestrian: 6 trajectories"]
    assert axes[0].get_xlabel() == "x along heading (m)" and axes[0].get_ylabel() == "y to the left (m)"
    assert [t.get_text() for t in axes[0].get_legend().get_texts()] == ["agent at t0", "mode 0: 30", "mode 1: 10"]
    np.testing.assert_array_equal(axes[0].lines[2].get_xdata(), np.r_[0.0, 2 * np.arange(1, 13)])


def test_loss_figure() -> None:
    fig = plots.loss_figure(np.arange(5), {"total": np.ones(5), "detection": np.zeros(5)}, "Training losses")
    (ax,) = fig.axes
    assert (ax.get_title(), ax.get_xlabel(), ax.get_ylabel()) == ("Training losses", "optimiser step",
                                                                  "loss (unitless)")
    assert _legend_texts(fig) == ["total", "detection"]


def test_bev_figure_from_plain_arrays() -> None:
    """Two ground-truth boxes (one evaluated), one predicted car with two modes, no lanes, marks."""
    square = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    gt = np.stack([square + [10.0, 0.0], square + [-5.0, 5.0]])
    future = np.stack([[[10.0, 0.0], [12.0, 0.0], [14.0, 0.0]], [[-5.0, 5.0]] * 3])
    modes = np.array([[[[10.2, 0.0], [12.0, 0.0], [14.0, 0.0]], [[10.2, 0.0], [12.0, 1.0], [13.0, 2.0]]]])
    frame = plots.BevFrame(title="run r: scene-1, sample 1", gt_corners=gt, gt_evaluated=np.array([True, False]),
                           gt_future=future, pred_corners=(square + [10.2, 0.0])[None], pred_class=np.array([0]),
                           pred_score=np.array([1.0]), modes=modes, mode_prob=np.array([[3.0, 1.0]]),
                           matched=np.array([True]), false_positive=np.array([False]), missed=np.array([False, False]),
                           links=np.array([[[10.2, 0.0], [10.0, 0.0]]]))
    fig = plots.bev_figure(frame, ("car", "truck"), 20.0, lanes=False)
    (ax,) = fig.axes
    assert ax.get_title(loc="left") == "run r: scene-1, sample 1"
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x forward (m)", "y left (m)")
    texts = _legend_texts(fig)
    assert "lane" not in texts and texts[-1] == "car" and "missed ground truth" in texts
    by_gid = {c.get_gid(): c for c in ax.get_children() if c.get_gid()}
    assert len(by_gid["gt-boxes"].get_paths()) == 1 and len(by_gid["gt-boxes-not-evaluated"].get_paths()) == 1
    assert len(by_gid["forecast-modes"].get_paths()) == 2 and len(by_gid["matched"].get_offsets()) == 1
    np.testing.assert_allclose(by_gid["forecast-modes"].get_colors()[:, 3], [0.15 + 0.85 * 0.75, 0.15 + 0.85 * 0.25])
    assert plots.png_bytes(fig)[:8] == b"\x89PNG\r\n\x1a\n"
