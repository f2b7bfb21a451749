"""The report's figures: matplotlib ``Figure`` objects (no pyplot state) rendered to PNG bytes.

Every function takes plain data (sequences, mappings, arrays) and returns PNG bytes (the BEV
also its :class:`FigureLayout`). Rendering is deterministic: fixed figure sizes and dpi, the Agg
canvas, and no ``Software`` or date metadata in the PNG, so the same data gives the same bytes on
the same matplotlib and fonts.

Labels next to boxes (the BEV here, the camera images in :mod:`lt3d.reports.gallery`) are placed
by :func:`place_labels`: greedily, in priority order, each at the first candidate position around
its box that stays inside the plot and overlaps no label placed before it; a label with no free
position becomes a numbered marker (placed the same way) whose text is listed beside the plot.
The placements are returned as data (:class:`FigureLayout`), so a test can check them.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Polygon, Rectangle

from lt3d.typing import NDArrayF64, NDArrayI64

DPI = 100
GROUP_COLOURS = {"Many": "#1f77b4", "Medium": "#ff7f0e", "Few": "#d62728"}
OTHER_COLOUR = "#7f7f7f"
_METHOD_COLOURS = ("#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3",
                   "#8c8c8c", "#ccb974", "#64b5cd")
_LINESTYLES = ("-", "--", ":", "-.")
#: BEV / image colours of the drawn box kinds (matplotlib hex; the gallery converts to BGR).
BOX_COLOURS = {"gt": "#2ca02c", "lidar": "#1f77b4", "fused": "#d62728", "camera_2d": "#ffbf00",
               "event": "#9400d3"}


def method_colour(i: int) -> str:
    """The colour of the ``i``-th method (cycling)."""
    return _METHOD_COLOURS[i % len(_METHOD_COLOURS)]


def to_png(fig: Figure) -> bytes:
    """Render a figure to PNG bytes (no metadata, fixed dpi)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def _finite(values: Sequence[float]) -> NDArrayF64:
    """Values with NaN (undefined) shown as 0 bars."""
    a = np.asarray(values, dtype=np.float64)
    return np.where(np.isfinite(a), a, 0.0)


def _legend_above(ax: Axes, title: str, n: int) -> None:
    """The title on the left and the legend on the right, both above the axes (off the bars)."""
    ax.set_title(title, loc="left", fontsize=10)
    ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncols=max(min(n, 5), 1), fontsize=8,
              frameon=False)


def _grouped_bars(ax: Axes, labels: Sequence[str], series: Mapping[str, Sequence[float]],
                  *, percent: bool = True) -> None:
    """Bars of each series side by side at each label."""
    n = max(len(series), 1)
    width = 0.8 / n
    x = np.arange(len(labels), dtype=np.float64)
    scale = 100.0 if percent else 1.0
    for i, (name, vals) in enumerate(series.items()):
        ax.bar(x - 0.4 + width * (i + 0.5), scale * _finite(vals), width, label=name,
               color=method_colour(i))
    ax.set_xticks(x, list(labels))
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)


def method_bars(groups: Sequence[str], series: Mapping[str, Sequence[float]]) -> bytes:
    """Bars of mAP per frequency group (x) for each method, in percent.

    Args:
        groups: the x labels (e.g. All, Many, Medium, Few, LCA1, LCA2).
        series: method -> one value in [0, 1] per label (NaN shown as 0).
    """
    fig = Figure(figsize=(9.0, 3.6), layout="constrained")
    ax = fig.add_subplot()
    _grouped_bars(ax, groups, series)
    ax.set_ylabel("mAP (%)")
    ax.set_ylim(0, 100)
    _legend_above(ax, "mAP by frequency group (LCA 0); hierarchical mAP (All)", len(series))
    return to_png(fig)


def class_histogram(classes: Sequence[str], counts: Sequence[int],
                    groups: Sequence[str | None], title: str) -> bytes:
    """GT count per class on a log scale, bars coloured by Many / Medium / Few.

    Classes with no GT get no bar and a ``0`` label.

    Args:
        classes: (C,) class names, in display order.
        counts: (C,) GT boxes per class.
        groups: (C,) the frequency group of each class (None: ungrouped, grey).
        title: the axes title.
    """
    fig = Figure(figsize=(11.0, 4.2), layout="constrained")
    ax = fig.add_subplot()
    c = np.asarray(counts, dtype=np.float64)
    x = np.arange(len(classes))
    colours = [GROUP_COLOURS.get(g or "", OTHER_COLOUR) for g in groups]
    ax.bar(x, np.where(c > 0, c, np.nan), color=colours)
    ax.set_yscale("log")
    top = float(c.max()) if c.size and c.max() > 0 else 1.0
    ax.set_ylim(0.8, top * 3.0)
    for xi, ci in zip(x, c, strict=True):
        ax.text(float(xi), max(float(ci), 0.9), f"{int(ci)}", ha="center", va="bottom",
                fontsize=8)
    ax.set_xticks(x, list(classes), rotation=45, ha="right")
    ax.set_ylabel("GT boxes (log scale)")
    ax.set_title(title)
    present = [g for g in GROUP_COLOURS if g in set(groups)]
    handles = [Patch(color=GROUP_COLOURS[g], label=g) for g in present]
    if any(g not in GROUP_COLOURS for g in groups):
        handles.append(Patch(color=OTHER_COLOUR, label="no group"))
    ax.legend(handles=handles, loc="upper right")
    ax.grid(axis="y", alpha=0.3, which="both")
    ax.set_axisbelow(True)
    return to_png(fig)


def ap_per_class(classes: Sequence[str], groups: Sequence[str | None],
                 series: Mapping[str, Sequence[float]]) -> bytes:
    """Per-class AP bars for each method (grouped), class labels coloured by group.

    Args:
        classes: (C,) class names in display order.
        groups: (C,) frequency group of each class.
        series: method -> (C,) AP in [0, 1] (NaN shown as 0).
    """
    fig = Figure(figsize=(12.0, 4.6), layout="constrained")
    ax = fig.add_subplot()
    _grouped_bars(ax, classes, series)
    ax.set_xticks(np.arange(len(classes)), list(classes), rotation=45, ha="right")
    for label, g in zip(ax.get_xticklabels(), groups, strict=True):
        label.set_color(GROUP_COLOURS.get(g or "", OTHER_COLOUR))
    ax.set_ylabel("AP (%), mean over thresholds, LCA 0")
    ax.set_ylim(0, 105)
    _legend_above(ax, "AP per class (labels coloured Many / Medium / Few)", len(series))
    return to_png(fig)


def pr_curves(panels: Sequence[tuple[str, Mapping[str, tuple[NDArrayF64, NDArrayF64, float]]]]
              ) -> bytes:
    """Precision-recall curves, one panel per class, one line per method.

    Args:
        panels: (title, method -> (recall (101,), precision (101,), AP)) per panel. Points after
            the last positive precision (beyond the method's maximum recall) are not drawn.
    """
    n = max(len(panels), 1)
    fig = Figure(figsize=(4.2 * n, 3.8), layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    for ax, (title, curves) in zip(axes, panels, strict=False):
        for i, (method, (recall, precision, ap)) in enumerate(curves.items()):
            pos = np.nonzero(precision > 0)[0]
            end = int(pos[-1]) + 1 if pos.size else 0
            label = f"{method} (AP {100 * ap:.1f})" if math.isfinite(ap) else method
            ax.plot(recall[:end], precision[:end], color=method_colour(i), label=label,
                    linewidth=1.8, linestyle=_LINESTYLES[i % len(_LINESTYLES)])
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.05)
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    return to_png(fig)


def confusion(superclass: str, classes: Sequence[str],
              matrices: Mapping[str, tuple[NDArrayF64, NDArrayI64]]) -> bytes:
    """Row-normalised confusion matrices of one superclass, one panel per method.

    Args:
        superclass: the superclass (title).
        classes: (K,) its classes (rows: GT, columns: predicted).
        matrices: method -> (fractions (K, K), counts (K, K)); NaN rows have no matched GT.
    """
    k = len(classes)
    n = max(len(matrices), 1)
    side = 1.2 + 0.45 * k
    fig = Figure(figsize=(side * n + 1.0, side + 0.6), layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    image = None
    for ax, (method, (frac, count)) in zip(axes, matrices.items(), strict=False):
        image = ax.imshow(np.where(np.isfinite(frac), frac, 0.0), vmin=0.0, vmax=1.0,
                          cmap="Blues")
        for (r, c), v in np.ndenumerate(count):
            if v or np.isfinite(frac[r, c]):
                dark = np.isfinite(frac[r, c]) and frac[r, c] > 0.5
                ax.text(c, r, f"{int(v)}", ha="center", va="center", fontsize=7,
                        color="white" if dark else "black")
        ax.set_xticks(np.arange(k), list(classes), rotation=60, ha="right", fontsize=7)
        ax.set_yticks(np.arange(k), list(classes), fontsize=7)
        ax.set_xlabel("predicted class")
        ax.set_ylabel("GT class")
        ax.set_title(f"{superclass}: {method}", fontsize=9)
    if image is not None:
        fig.colorbar(image, ax=list(axes), shrink=0.8, label="fraction of the GT row")
    return to_png(fig)


def breakdown_bars(labels: Sequence[str], series: Mapping[str, Sequence[float]], ylabel: str,
                   title: str, notes: Sequence[str] = ()) -> bytes:
    """Grouped bars of a breakdown (distance bins or visibility levels), values in [0, 1].

    Args:
        labels: (B,) the bins.
        series: method -> (B,) values (NaN: undefined, shown as 0).
        ylabel: the y label.
        title: the title.
        notes: (B,) a line under each bin label (e.g. the GT count).
    """
    fig = Figure(figsize=(6.4, 3.8), layout="constrained")
    ax = fig.add_subplot()
    _grouped_bars(ax, labels, series)
    if notes:
        ax.set_xticks(np.arange(len(labels)),
                      [f"{lab}\n{note}" for lab, note in zip(labels, notes, strict=True)])
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 105)
    _legend_above(ax, title, len(series))
    return to_png(fig)


def ablation_bars(rows: Sequence[str], columns: Sequence[str],
                  values: Sequence[Sequence[float]]) -> bytes:
    """The ablation rows as grouped bars: x = metric column, one bar per row.

    Args:
        rows: (R,) row names.
        columns: (K,) metric names.
        values: (R, K) values in [0, 1].
    """
    series = {r: list(v) for r, v in zip(rows, values, strict=True)}
    fig = Figure(figsize=(9.0, 3.6), layout="constrained")
    ax = fig.add_subplot()
    _grouped_bars(ax, columns, series)
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    _legend_above(ax, "Ablation of the fusion steps", len(rows))
    return to_png(fig)


# -- label placement -----------------------------------------------------------------------------
Rect = tuple[float, float, float, float]
"""``(x0, y0, x1, y1)`` in image pixels, y down, ``x0 <= x < x1``, ``y0 <= y < y1``."""


def overlaps(a: Rect, b: Rect) -> bool:
    """Whether two rectangles share area (touching edges do not)."""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _candidates(anchor: Rect, w: float, h: float, gap: float) -> Iterator[tuple[float, float]]:
    """Top-left corners to try for a ``w`` x ``h`` label of the box ``anchor``, best first."""
    x0, y0, x1, y1 = anchor
    yield x0, y0 - h - gap  # above, left-aligned
    yield x0, y1 + gap  # below, left-aligned
    yield x1 - w, y0 - h - gap  # above, right-aligned
    yield x1 - w, y1 + gap  # below, right-aligned
    yield x1 + gap, y0  # right of the box
    yield x0 - w - gap, y0  # left of the box
    yield x1 + gap, y1 - h
    yield x0 - w - gap, y1 - h
    yield x0 + gap, y0 + gap  # inside, top-left
    for k in range(1, 13):  # stacked further above and below, then also beside
        for x in (x0, x1 - w, x1 + gap, x0 - w - gap):
            yield x, y0 - h - gap - k * (h + gap)
            yield x, y1 + gap + k * (h + gap)


def place_labels(sizes: Sequence[tuple[float, float]], anchors: Sequence[Rect], bounds: Rect,
                 taken: Sequence[Rect] = (), gap: float = 1.0) -> list[Rect | None]:
    """Greedy label placement: each label, in order, at its first free candidate position.

    Args:
        sizes: (N,) label width and height, pixels.
        anchors: (N,) the box each label names.
        bounds: the area labels must stay inside (the plot).
        taken: rectangles labels must not overlap (labels already placed).
        gap: pixels between a label and its box.

    Returns:
        (N,) the label rectangles (inside ``bounds``, pairwise disjoint and disjoint from
        ``taken``), None where no candidate is free.
    """
    placed: list[Rect] = list(taken)
    out: list[Rect | None] = []
    bx0, by0, bx1, by1 = bounds
    for (w, h), anchor in zip(sizes, anchors, strict=True):
        got: Rect | None = None
        if w <= bx1 - bx0 and h <= by1 - by0:
            for x, y in _candidates(anchor, w, h, gap):
                x = min(max(x, bx0), bx1 - w)
                y = min(max(y, by0), by1 - h)
                rect = (x, y, x + w, y + h)
                if not any(overlaps(rect, p) for p in placed):
                    got = rect
                    break
        if got is not None:
            placed.append(got)
        out.append(got)
    return out


@dataclass(frozen=True)
class PlacedLabel:
    """A label drawn on a figure: its text, rectangle (image pixels, y down) and kind.

    Kinds: ``label`` (the text beside its box), ``marker`` (a number whose text is in the key).
    """

    text: str
    rect: Rect
    kind: str = "label"


@dataclass(frozen=True)
class FigureLayout:
    """Where things are in a rendered figure (image pixels, y down).

    Attributes:
        size: the image's width and height.
        plot: the plot area (the axes, or the camera image itself).
        legend: the legend's rectangle (outside the plot).
        labels: the labels placed in the plot.
        key: the rectangle of the key of numbered markers (outside the plot), if any.
    """

    size: tuple[int, int]
    plot: Rect
    legend: Rect
    labels: tuple[PlacedLabel, ...]
    key: Rect | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: rectangles as lists, labels as ``[x0, y0, x1, y1, text, kind]``."""
        return {"size": list(self.size), "plot": [float(v) for v in self.plot],
                "legend": [float(v) for v in self.legend],
                "key": None if self.key is None else [float(v) for v in self.key],
                "labels": [[*(float(v) for v in lab.rect), lab.text, lab.kind]
                           for lab in self.labels]}


BevBox = tuple[NDArrayF64, str, str]
"""A footprint to draw: ((4, 2) corners x/y in metres, the kind (a key of BOX_COLOURS), a label
or "")."""

_BEV_FONT = 7
_LABEL_PAD_PX = 2.0


def _display_rect(bbox: Any, height: float) -> Rect:
    """A matplotlib display bbox (y up) as image pixels (y down)."""
    return (float(bbox.x0), height - float(bbox.y1), float(bbox.x1), height - float(bbox.y0))


def bev(boxes: Sequence[BevBox], title: str, half_range_m: float = 50.0,
        focus_xy: tuple[float, float] | None = None) -> tuple[bytes, FigureLayout]:
    """A top-down view in the LiDAR frame (x forward, y left) with box footprints.

    The front edge of each footprint (its first two corners) is drawn thicker to show the
    heading. The legend is outside the axes (on the right); the labels are placed by
    :func:`place_labels` in the order given (numbered markers listed under the legend when no
    position is free).

    Args:
        boxes: the footprints (see :data:`BevBox`).
        title: the title.
        half_range_m: the view spans ``[-r, r]`` on both axes (around the ego).
        focus_xy: a point to ring (the example's box).

    Returns:
        The PNG and where its plot, legend and labels are.
    """
    fig = Figure(figsize=(6.6, 5.0), dpi=DPI, layout="constrained")
    ax = fig.add_subplot()
    screen: list[tuple[NDArrayF64, str, str]] = []
    for xy, kind, label in boxes:
        colour = BOX_COLOURS[kind]
        # Plot y to the left: screen x = -y, screen y = x (forward is up).
        pts = np.column_stack([-xy[:, 1], xy[:, 0]])
        width = {"event": 2.2, "fused": 1.8, "gt": 1.6}.get(kind, 1.0)
        ax.add_patch(Polygon(pts, closed=True, fill=False, edgecolor=colour, linewidth=width))
        ax.plot(pts[:2, 0], pts[:2, 1], color=colour, linewidth=2.4 if kind == "event" else 1.6)
        if label:
            screen.append((pts, kind, label))
    if focus_xy is not None:
        ax.add_patch(Polygon(_ring(-focus_xy[1], focus_xy[0], 4.0), closed=True, fill=False,
                             edgecolor=BOX_COLOURS["event"], linewidth=1.0, linestyle=":"))
    ax.plot([0.0], [0.0], marker="^", color="black", markersize=8)
    ax.set_xlim(-half_range_m, half_range_m)
    ax.set_ylim(-half_range_m, half_range_m)
    ax.set_aspect("equal")
    ax.set_xlabel("-y: metres to the right of the ego")
    ax.set_ylabel("x: metres forward of the ego")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    handles = [Patch(edgecolor=BOX_COLOURS[k], facecolor="none", label=lab)
               for k, lab in (("gt", "GT"), ("lidar", "LiDAR"), ("fused", "other changes"),
                              ("event", "this example"))]
    legend = ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                       borderaxespad=0.0, fontsize=_BEV_FONT)
    # Lay the figure out once with the legend outside the axes, then freeze that layout: the
    # labels are placed in the pixels of the final image.
    canvas = FigureCanvasAgg(fig)
    canvas.draw()  # type: ignore[no-untyped-call]
    fig.set_layout_engine("none")
    renderer = canvas.get_renderer()  # type: ignore[no-untyped-call]
    width_px, height_px = float(fig.bbox.width), float(fig.bbox.height)
    plot = _display_rect(ax.get_window_extent(renderer), height_px)
    legend_rect = _display_rect(legend.get_window_extent(renderer), height_px)

    def text_at(rect: Rect, text: str, colour: str) -> None:
        fig.add_artist(Rectangle((rect[0] / width_px, 1.0 - rect[3] / height_px),
                                 (rect[2] - rect[0]) / width_px, (rect[3] - rect[1]) / height_px,
                                 transform=fig.transFigure, facecolor="white", alpha=0.85,
                                 edgecolor=colour, linewidth=0.6, zorder=5))
        fig.text((rect[0] + _LABEL_PAD_PX) / width_px,
                 1.0 - (rect[3] - _LABEL_PAD_PX) / height_px, text, fontsize=_BEV_FONT,
                 color=colour, ha="left", va="bottom", zorder=6)

    def size_of(text: str) -> tuple[float, float]:
        t = fig.text(0.0, 0.0, text, fontsize=_BEV_FONT)
        ext = t.get_window_extent(renderer)
        t.remove()
        return (float(np.ceil(ext.width)) + 2 * _LABEL_PAD_PX,
                float(np.ceil(ext.height)) + 2 * _LABEL_PAD_PX)

    anchors: list[Rect] = []
    for pts, _, _ in screen:
        d = ax.transData.transform(pts)
        anchors.append((float(d[:, 0].min()), height_px - float(d[:, 1].max()),
                        float(d[:, 0].max()), height_px - float(d[:, 1].min())))
    placed: list[PlacedLabel] = []
    keyed: list[tuple[str, str]] = []
    for (_, kind, label), anchor in zip(screen, anchors, strict=True):
        colour = BOX_COLOURS[kind]
        taken = [p.rect for p in placed]
        rect = place_labels([size_of(label)], [anchor], plot, taken)[0]
        if rect is None:  # no free position: a numbered marker, its text in the key
            number = str(len(keyed) + 1)
            rect = place_labels([size_of(number)], [anchor], plot, taken)[0]
            keyed.append((f"{number}: {label}" if rect is not None
                          else f"{number}: {label} (no room to mark it)", colour))
            if rect is not None:
                text_at(rect, number, colour)
                placed.append(PlacedLabel(number, rect, "marker"))
            continue
        text_at(rect, label, colour)
        placed.append(PlacedLabel(label, rect))
    key: Rect | None = None
    if keyed:
        y = legend_rect[3] + 6.0
        x0 = legend_rect[0]
        right = x0
        for text, colour in keyed:
            t = fig.text(x0 / width_px, 1.0 - y / height_px, text, fontsize=_BEV_FONT,
                         color=colour, ha="left", va="top")
            ext = t.get_window_extent(renderer)
            right = max(right, float(ext.x1))
            y += float(ext.height) + 2.0
        key = (x0, legend_rect[3] + 6.0, right, y)
    png = to_png(fig)
    return png, FigureLayout((round(width_px), round(height_px)), plot, legend_rect,
                             tuple(placed), key)


def _ring(cx: float, cy: float, r: float) -> NDArrayF64:
    t = np.linspace(0.0, 2.0 * np.pi, 33)[:-1]
    return np.column_stack([cx + r * np.cos(t), cy + r * np.sin(t)])
