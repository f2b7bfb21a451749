"""Gallery labels placed without overlap, legends outside the plot (issue 16 item 1)."""

from __future__ import annotations

from itertools import combinations

import numpy as np

from lt3d.reports import plots
from lt3d.reports.plots import overlaps, place_labels


def _inside(r: plots.Rect, bounds: plots.Rect) -> bool:
    return bounds[0] <= r[0] < r[2] <= bounds[2] and bounds[1] <= r[1] < r[3] <= bounds[3]


def test_crowded_labels_are_disjoint_and_inside() -> None:
    bounds = (0.0, 0.0, 320.0, 180.0)
    rng = np.random.default_rng(7)
    anchors = []
    for _ in range(40):  # boxes piled into the image centre, many overlapping
        x, y = rng.uniform(120, 180), rng.uniform(70, 110)
        anchors.append((x, y, x + rng.uniform(5, 30), y + rng.uniform(5, 30)))
    sizes = [(float(rng.integers(30, 90)), 13.0) for _ in anchors]
    got = place_labels(sizes, anchors, bounds)
    placed = [r for r in got if r is not None]
    assert len(placed) >= 20
    for a, b in combinations(placed, 2):
        assert not overlaps(a, b), (a, b)
    for r, (w, h) in zip(got, sizes, strict=True):
        if r is not None:
            assert _inside(r, bounds) and (r[2] - r[0], r[3] - r[1]) == (w, h)
    # the naive rule (each label just above its box) would have overlapped
    naive = [(a[0], a[1] - h, a[0] + w, a[1]) for a, (w, h) in zip(anchors, sizes, strict=True)]
    assert any(overlaps(a, b) for a, b in combinations(naive, 2))
    # the same input, the same placement
    assert place_labels(sizes, anchors, bounds) == got


def test_no_room_gives_none_and_taken_is_respected() -> None:
    bounds = (0.0, 0.0, 100.0, 20.0)
    taken = [(0.0, 0.0, 100.0, 10.0)]
    got = place_labels([(60.0, 10.0), (60.0, 10.0), (200.0, 5.0)], [(10.0, 5.0, 20.0, 15.0)] * 3,
                       bounds, taken)
    assert got[0] is not None and not overlaps(got[0], taken[0])
    assert got[1] is None  # the one free row is taken by the first label
    assert got[2] is None  # wider than the plot


def test_overlaps_is_strict() -> None:
    assert overlaps((0, 0, 10, 10), (5, 5, 15, 15))
    assert not overlaps((0, 0, 10, 10), (10, 0, 20, 10))  # touching edges
    assert not overlaps((0, 0, 10, 10), (0, 10, 10, 20))


def _square(cx: float, cy: float, s: float = 1.0) -> np.ndarray:
    return np.array([[cx + s, cy + s], [cx + s, cy - s], [cx - s, cy - s], [cx - s, cy + s]])


def test_bev_legend_outside_and_labels_disjoint() -> None:
    # Twelve labelled boxes within a few metres: labels must move out of one another's way;
    # those with no room left become numbered markers listed in a key beside the axes.
    boxes: list[plots.BevBox] = [(_square(10.0, 0.0, 2.0), "event",
                                  "LiDAR car 0.91 -> mmlf truck 0.80")]
    boxes += [(_square(10.0 + 0.8 * i, 1.5 * (i % 3)), "gt", f"GT construction_vehicle {i}")
              for i in range(11)]
    boxes += [(_square(-5.0, 3.0), "lidar", ""), (_square(12.0, -2.0), "fused", "")]
    png, lay = plots.bev(boxes, "relabelled: a crowded sample", half_range_m=20.0,
                         focus_xy=(10.0, 0.0))
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = lay.size
    assert (w, h) == (660, 500)
    assert not overlaps(lay.legend, lay.plot) and lay.legend[0] >= lay.plot[2]
    rects = [lab.rect for lab in lay.labels]
    assert len(rects) >= 6
    for a, b in combinations(rects, 2):
        assert not overlaps(a, b), (a, b)
    for r in rects:
        assert _inside(r, lay.plot)
    assert lay.labels[0].text == "LiDAR car 0.91 -> mmlf truck 0.80"  # the example first
    markers = [lab for lab in lay.labels if lab.kind == "marker"]
    if markers or len(lay.labels) < 12:
        assert lay.key is not None and not overlaps(lay.key, lay.plot)
    d = lay.as_dict()
    assert d["size"] == [w, h] and len(d["labels"]) == len(rects)
