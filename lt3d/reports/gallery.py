"""The report's gallery: samples where fusion changed a LiDAR detection, drawn in image and BEV.

Events. A fused entry keeps the LiDAR table's rows (less the deleted ones) with their boxes
unchanged, so each LiDAR row is found in the fused table by its sample and box (centre and
size). A LiDAR row is

* ``relabelled`` when its fused class differs from its LiDAR class;
* ``dropped`` when it has no fused row (a score gate, or MMF's filter deleted it);
* ``suppressed`` when its fused score is at most :data:`SUPPRESS_RATIO` times its LiDAR score
  (from a LiDAR score of at least :data:`MIN_SCORE`).

Choice. Per (method, kind), events are ordered by decreasing LiDAR score (then sample token and
detection index); the examples are taken round-robin over relabelled, dropped, suppressed and the
methods, at most one per sample, up to ``max_examples``: the same inputs give the same examples.

Drawing. The camera image is the one the event box projects into with the largest area. 3D boxes
(GT, LiDAR, fused) are drawn as their projected 2D boxes (:mod:`lt3d.geometry.camera`, ``clip``
rule with the hull cut to the image: the boxes late fusion compares with the 2D detections),
with the 2D detections of that image; LiDAR and 2D boxes under :data:`MIN_SCORE` are not drawn.
A fused box is its LiDAR box, so the fused boxes drawn are the ones fusion changed in the
sample: the example's and the method's other events there, labelled with what changed. The BEV is a
top-down view of the ego frame at the sample's LIDAR_TOP key frame (x forward, y left).
A metadata-only dataset (``lt3d synth --metadata-only``, a nuScenes metadata download: tables
without sensor files, :func:`has_images`) has no camera images: its examples are drawn in BEV
only, each noting that there are no images.

Labels. In both views the labels are placed without overlapping one another
(:func:`lt3d.reports.plots.place_labels`), in priority order: the example, the other changes,
GT, 2D detections; a label with no free position becomes a numbered marker whose text is listed
in a key outside the image. Legends are outside the image (a strip under the camera image, on the
right of the BEV axes). Each :class:`Example` carries the placements
(:class:`~lt3d.reports.plots.FigureLayout`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.geometry.boxes import Boxes3D
from lt3d.geometry.camera import PinholeCamera
from lt3d.geometry.se3 import SE3
from lt3d.io.schemas import BOX_FIELDS
from lt3d.reports import plots
from lt3d.reports.sensors import NO_IMAGES, has_images
from lt3d.typing import NDArrayF64, NDArrayI64

KINDS = ("relabelled", "dropped", "suppressed")
SUPPRESS_RATIO = 0.5
MIN_SCORE = 0.3
IMAGE_WIDTH_PX = 640
_JOIN_KEYS = ["sample_token", "tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m"]
#: Footprint corners (bottom face, front edge first) in lt3d.geometry.boxes corner order.
_FOOTPRINT = [3, 2, 6, 7]


@dataclass(frozen=True)
class FusedMethod:
    """One fused method's tables.

    Attributes:
        method: the method's name in the run.
        fused: its detections (``detections_3d``).
        camera_2d: the 2D detections it fused (``detections_2d``), or None (e.g. ``mmf``).
    """

    method: str
    fused: pa.Table
    camera_2d: pa.Table | None


@dataclass(frozen=True)
class Event:
    """A LiDAR detection that fusion changed.

    Attributes:
        method: the fused method.
        kind: one of :data:`KINDS`.
        sample_token: the sample.
        lidar_row: the row in the LiDAR table.
        lidar_class: the LiDAR class.
        lidar_score: the LiDAR score.
        fused_class: the fused class (None when dropped).
        fused_score: the fused score (NaN when dropped).
    """

    method: str
    kind: str
    sample_token: str
    lidar_row: int
    lidar_class: str
    lidar_score: float
    fused_class: str | None
    fused_score: float

    def short(self) -> str:
        """A short label: ``lidar class -> fused class`` (or ``removed``)."""
        if self.kind == "dropped":
            return f"{self.lidar_class}: removed"
        if self.kind == "suppressed":
            return f"{self.lidar_class} {self.lidar_score:.2f}->{self.fused_score:.2f}"
        return f"{self.lidar_class}->{self.fused_class}"

    def describe(self) -> str:
        """One line: what fusion did to the box."""
        head = f"LiDAR {self.lidar_class} {self.lidar_score:.2f}"
        if self.kind == "dropped":
            return f"{head} -> removed by {self.method}"
        return f"{head} -> {self.method} {self.fused_class} {self.fused_score:.2f}"


@dataclass(frozen=True)
class Example:
    """A gallery example.

    Attributes:
        event: the event shown.
        caption: the caption (what is drawn and what changed).
        camera_png: the camera image with boxes, or None (the box is in no camera image).
        bev_png: the BEV plot.
        channel: the camera channel shown.
        camera_layout: where the camera image's labels and legend are (None without image).
        bev_layout: where the BEV's axes, legend and labels are.
    """

    event: Event
    caption: str
    camera_png: bytes | None
    bev_png: bytes
    channel: str | None
    camera_layout: plots.FigureLayout | None = None
    bev_layout: plots.FigureLayout | None = None


@dataclass(frozen=True)
class MethodEvents:
    """One method's events as columns (no object per LiDAR row; :class:`Event` on demand).

    Attributes:
        method: the fused method.
        joined: the LiDAR rows joined to their fused rows, in LiDAR row order: ``_row``,
            ``sample_token``, ``class_name``, ``score``, ``fused_class``, ``fused_score``.
        kinds: per kind of :data:`KINDS`, the rows of ``joined`` that are events of that kind.
    """

    method: str
    joined: pa.Table
    kinds: dict[str, NDArrayI64]

    def event(self, kind: str, i: int) -> Event:
        """The event at row ``i`` of ``joined``."""
        r = self.joined.slice(i, 1).to_pylist()[0]
        dropped = kind == "dropped"
        return Event(self.method, kind, str(r["sample_token"]), int(r["_row"]),
                     str(r["class_name"]), float(r["score"]),
                     None if dropped else str(r["fused_class"]),
                     float("nan") if dropped else float(r["fused_score"]))

    def in_sample(self, token: str) -> list[Event]:
        """The method's events in one sample: by kind (:data:`KINDS` order), then row."""
        here = np.nonzero(pc.equal(self.joined.column("sample_token"), token)
                          .to_numpy(zero_copy_only=False))[0]
        return [self.event(kind, int(i)) for kind in KINDS
                for i in np.intersect1d(self.kinds[kind], here)]

    def all(self) -> list[Event]:
        """Every event: by kind, then row."""
        return [self.event(kind, int(i)) for kind in KINDS for i in self.kinds[kind]]


def method_events(method: str, lidar: pa.Table, fused: pa.Table) -> MethodEvents:
    """Every LiDAR row that ``fused`` relabelled, dropped or suppressed (module docstring)."""
    left = lidar.select([*_JOIN_KEYS, "class_name", "score"]).append_column(
        "_row", pa.array(np.arange(lidar.num_rows, dtype=np.int64)))
    right = fused.select([*_JOIN_KEYS, "class_name", "score"]).rename_columns(
        [*_JOIN_KEYS, "fused_class", "fused_score"])
    joined = left.join(right, _JOIN_KEYS, join_type="left outer").sort_by("_row").select(
        ["_row", "sample_token", "class_name", "score", "fused_class", "fused_score"])
    score = joined.column("score").to_numpy()
    fscore = joined.column("fused_score").to_numpy(zero_copy_only=False).astype(np.float64)
    dropped = np.isnan(fscore)
    same = pc.equal(joined.column("class_name"), joined.column("fused_class"))
    relabelled = ~dropped & ~pc.fill_null(same, True).to_numpy(zero_copy_only=False)
    suppressed = (~dropped & ~relabelled & (score >= MIN_SCORE)
                  & (fscore <= SUPPRESS_RATIO * score))
    kinds = {"relabelled": np.nonzero(relabelled)[0], "dropped": np.nonzero(dropped)[0],
             "suppressed": np.nonzero(suppressed)[0]}
    return MethodEvents(method, joined, kinds)


def find_events(method: str, lidar: pa.Table, fused: pa.Table) -> list[Event]:
    """Every LiDAR row that ``fused`` relabelled, dropped or suppressed, as :class:`Event`."""
    return method_events(method, lidar, fused).all()


def choose_events(methods: Sequence[MethodEvents], max_examples: int) -> list[Event]:
    """Up to ``max_examples`` events, one per sample, round-robin over kind and method.

    Per (kind, method) the events are ordered by decreasing LiDAR score, then sample token and
    LiDAR row (sorted as columns); only the events taken or skipped become objects.
    """
    queues: list[tuple[MethodEvents, str, NDArrayI64]] = []
    by_name = sorted(methods, key=lambda m: m.method)
    for kind in KINDS:
        for m in by_name:
            idx = m.kinds[kind]
            if idx.size == 0:
                continue
            tokens = pc.rank(m.joined.column("sample_token").take(pa.array(idx)),
                             sort_keys="ascending", tiebreaker="dense").to_numpy()
            score = m.joined.column("score").to_numpy()[idx]
            rows = m.joined.column("_row").to_numpy()[idx]
            queues.append((m, kind, idx[np.lexsort((rows, tokens, -score))]))
    heads = [0] * len(queues)
    tokens_of = [m.joined.column("sample_token") for m, _, _ in queues]
    chosen: list[Event] = []
    used: set[str] = set()
    while len(chosen) < max_examples and any(h < len(q[2]) for h, q in zip(heads, queues,
                                                                              strict=True)):
        for j, (m, kind, order) in enumerate(queues):
            while heads[j] < len(order) and tokens_of[j][int(order[heads[j]])].as_py() in used:
                heads[j] += 1
            if heads[j] < len(order) and len(chosen) < max_examples:
                e = m.event(kind, int(order[heads[j]]))
                heads[j] += 1
                chosen.append(e)
                used.add(e.sample_token)
    return chosen


def _rows(table: pa.Table, column: str, value: str) -> pa.Table:
    return table.filter(pc.field(column) == value)


def _boxes(table: pa.Table) -> Boxes3D:
    if table.num_rows == 0:
        return Boxes3D.empty()
    return Boxes3D.from_columns({f: table.column(f).to_numpy() for f in BOX_FIELDS})


def _bgr(hex_colour: str) -> tuple[int, int, int]:
    h = hex_colour.lstrip("#")
    r, g, b = (int(h[i:i + 2], 16) for i in (0, 2, 4))
    return (b, g, r)


def _pick_camera(box: Boxes3D, cams: pa.Table) -> int | None:
    """Row of ``cams`` whose image shows the box with the largest area (None: no camera)."""
    best, best_area = None, 0.0
    for i, row in enumerate(cams.to_pylist()):
        proj = PinholeCamera.from_sensor_row(row).project_boxes(box, hull=True)
        if proj.valid[0]:
            x1, y1, x2, y2 = proj.xyxy[0]
            area = float((x2 - x1) * (y2 - y1))
            if area > best_area:
                best, best_area = i, area
    return best


_FONT = cv2.FONT_HERSHEY_SIMPLEX
_FONT_SCALE = 0.4


@dataclass(frozen=True)
class _LabelRequest:
    """A label to place: its text, colour (BGR) and the box it names (image pixels)."""

    text: str
    colour: tuple[int, int, int]
    anchor: plots.Rect


def _text_size(text: str) -> tuple[int, int, int]:
    """Width, height (to the baseline) and descent of ``text`` in the labels' font."""
    (tw, th), base = cv2.getTextSize(text, _FONT, _FONT_SCALE, 1)
    return int(tw), int(th), int(base)


def _label_size(text: str) -> tuple[float, float]:
    tw, th, base = _text_size(text)
    return float(tw + 4), float(th + base + 4)


def _draw_label(img: cv2.typing.MatLike, rect: plots.Rect, text: str,
                colour: tuple[int, int, int]) -> None:
    """A filled label rectangle ``[x0, x1) x [y0, y1)`` with white text."""
    x0, y0, x1, y1 = (int(v) for v in rect)
    _, th, _ = _text_size(text)
    cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), colour, cv2.FILLED)
    cv2.putText(img, text, (x0 + 2, y0 + 2 + th), _FONT, _FONT_SCALE, (255, 255, 255), 1,
                cv2.LINE_AA)


def _box_requests(img: cv2.typing.MatLike, xyxy: NDArrayF64, scale: float, colour: str,
                  labels: Sequence[str] | None, thickness: int = 1) -> list[_LabelRequest]:
    """Draw the boxes; return their labels to place (boxes wholly outside the image: none)."""
    bgr = _bgr(colour)
    h, w = img.shape[:2]
    out: list[_LabelRequest] = []
    for i, (x1, y1, x2, y2) in enumerate(xyxy):
        if not np.isfinite(x1):
            continue
        p1 = (round(x1 * scale), round(y1 * scale))
        p2 = (round(x2 * scale), round(y2 * scale))
        cv2.rectangle(img, p1, p2, bgr, thickness, cv2.LINE_AA)
        if labels is not None and labels[i]:
            anchor = (float(max(p1[0], 0)), float(max(p1[1], 0)), float(min(p2[0] + 1, w)),
                      float(min(p2[1] + 1, h)))
            if anchor[0] < anchor[2] and anchor[1] < anchor[3]:
                out.append(_LabelRequest(labels[i], bgr, anchor))
    return out


def _place_and_draw(img: cv2.typing.MatLike, requests: Sequence[_LabelRequest]
                    ) -> tuple[list[plots.PlacedLabel], list[tuple[str, tuple[int, int, int]]]]:
    """Place the labels in order (module docstring) and draw them.

    Returns the placements and the key lines of the numbered markers.
    """
    h, w = img.shape[:2]
    bounds = (0.0, 0.0, float(w), float(h))
    placed: list[plots.PlacedLabel] = []
    keyed: list[tuple[str, tuple[int, int, int]]] = []
    for req in requests:
        taken = [p.rect for p in placed]
        rect = plots.place_labels([_label_size(req.text)], [req.anchor], bounds, taken)[0]
        if rect is not None:
            _draw_label(img, rect, req.text, req.colour)
            placed.append(plots.PlacedLabel(req.text, rect))
            continue
        number = str(len(keyed) + 1)
        rect = plots.place_labels([_label_size(number)], [req.anchor], bounds, taken)[0]
        if rect is None:
            keyed.append((f"{number}: {req.text} (no room to mark it)", req.colour))
            continue
        _draw_label(img, rect, number, req.colour)
        placed.append(plots.PlacedLabel(number, rect, "marker"))
        keyed.append((f"{number}: {req.text}", req.colour))
    return placed, keyed


def _strip(width: int, items: Sequence[tuple[str, tuple[int, int, int]]], *, swatch: bool
           ) -> cv2.typing.MatLike:
    """White rows under an image: legend items (a coloured swatch and the text), wrapped."""
    rows: list[list[tuple[str, tuple[int, int, int], int]]] = [[]]
    x = 6
    for text, colour in items:
        tw = _text_size(text)[0]
        step = (21 if swatch else 0) + tw + 14
        if rows[-1] and x + step > width:
            rows.append([])
            x = 6
        rows[-1].append((text, colour, x))
        x += step
    strip = np.full((20 * len(rows) + 4, width, 3), 255, dtype=np.uint8)
    for r, row in enumerate(rows):
        base = 20 * r + 16
        for text, colour, x0 in row:
            if swatch:
                cv2.rectangle(strip, (x0, base - 10), (x0 + 16, base), colour, 2)
            cv2.putText(strip, text, (x0 + (21 if swatch else 0), base), _FONT, _FONT_SCALE,
                        colour if not swatch else (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def _camera_png(event: Event, others: Sequence[Event], cam_row: dict[str, object],
                dataroot: Path, gt: pa.Table, gt_cls: list[str], lidar: pa.Table,
                camera_2d: pa.Table | None
                ) -> tuple[bytes | None, str, plots.FigureLayout | None]:
    """The image with the boxes drawn and where its labels are, or None and why.

    ``lidar`` holds the sample's LiDAR rows; the events' ``lidar_row`` index it. Fused boxes
    are the LiDAR boxes, so only those that fusion changed (``others``, and the example) are
    drawn in the fused colours.
    """
    path = dataroot / str(cam_row["file_path"])
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return None, f"image {path} could not be read", None
    cam = PinholeCamera.from_sensor_row(cam_row)
    scale = IMAGE_WIDTH_PX / cam.width_px
    img = cv2.resize(img, (IMAGE_WIDTH_PX, round(cam.height_px * scale)),
                     interpolation=cv2.INTER_AREA)
    colours = plots.BOX_COLOURS
    two_d: list[_LabelRequest] = []
    if camera_2d is not None:
        dets = _rows(camera_2d, "sample_data_token", str(cam_row["sample_data_token"]))
        dets = dets.filter(pc.field("score") >= MIN_SCORE)
        xyxy = np.column_stack([dets.column(c).to_numpy() for c in
                                ("x1_px", "y1_px", "x2_px", "y2_px")]).reshape(-1, 4)
        two_d = _box_requests(img, xyxy, scale, colours["camera_2d"],
                              [f"2D {c}" for c in dets.column("class_name").to_pylist()])
    gt_labels = _box_requests(img, cam.project_boxes(_boxes(gt), hull=True).xyxy, scale,
                              colours["gt"], [f"GT {c}" for c in gt_cls], thickness=3)
    kept = lidar.filter(pc.field("score") >= MIN_SCORE)
    _box_requests(img, cam.project_boxes(_boxes(kept), hull=True).xyxy, scale, colours["lidar"],
                  None)
    changed: list[list[_LabelRequest]] = []
    for evs, colour, thick, labels in ((others, colours["fused"], 2, [e.short() for e in others]),
                                       ([event], colours["event"], 3, [event.describe()])):
        rows = pa.array([e.lidar_row for e in evs], pa.int64())
        changed.append(_box_requests(img, cam.project_boxes(_boxes(lidar.take(rows)), hull=True
                                                            ).xyxy, scale, colour, labels,
                                     thickness=thick))
    # Labels last (over every box), placed in priority order.
    placed, keyed = _place_and_draw(img, [*changed[1], *changed[0], *gt_labels, *two_d])
    items = [("GT", colours["gt"]), (f"LiDAR >= {MIN_SCORE}", colours["lidar"])]
    if camera_2d is not None:
        items.append((f"2D >= {MIN_SCORE}", colours["camera_2d"]))
    items += [(f"other changes by {event.method}", colours["fused"]),
              ("this example", colours["event"])]
    h, w = img.shape[:2]
    legend = _strip(w, [(t, _bgr(c)) for t, c in items], swatch=True)
    parts = [img, legend]
    key: plots.Rect | None = None
    if keyed:
        key_strip = _strip(w, keyed, swatch=False)
        top = float(h + legend.shape[0])
        key = (0.0, top, float(w), top + key_strip.shape[0])
        parts.append(key_strip)
    out = np.vstack(parts)
    layout = plots.FigureLayout((int(out.shape[1]), int(out.shape[0])),
                                (0.0, 0.0, float(w), float(h)),
                                (0.0, float(h), float(w), float(h + legend.shape[0])),
                                tuple(placed), key)
    ok, buf = cv2.imencode(".png", out, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        return None, "the image could not be encoded", None
    return buf.tobytes(), "", layout


def _footprints(boxes: Boxes3D, ego_SE3_global: SE3) -> NDArrayF64:
    """(N, 4, 2) footprints in the ego frame."""
    if len(boxes) == 0:
        return np.zeros((0, 4, 2))
    return boxes.transform(ego_SE3_global).corners()[:, _FOOTPRINT, :2]


def _bev_png(event: Event, others: Sequence[Event], sample: dict[str, object], gt: pa.Table,
             gt_cls: list[str], lidar: pa.Table) -> tuple[bytes, plots.FigureLayout]:
    ego_SE3_global = SE3.from_columns(sample, "ego").inverse()
    event_xy = _footprints(_boxes(lidar.slice(event.lidar_row, 1)), ego_SE3_global)[0]
    centre = event_xy.mean(axis=0)
    # Drawn in this order; labelled (placed) in list order: the example first, then the GT
    # within 10 m of it, nearest first.
    gt_near: list[tuple[float, plots.BevBox]] = []
    gt_far: list[plots.BevBox] = []
    for xy, c in zip(_footprints(_boxes(gt), ego_SE3_global), gt_cls, strict=True):
        d = float(np.hypot(*(xy.mean(axis=0) - centre)))
        if d < 10.0:
            gt_near.append((d, (xy, "gt", f"GT {c}")))
        else:
            gt_far.append((xy, "gt", ""))
    kept = lidar.filter(pc.field("score") >= MIN_SCORE)
    rows = pa.array([e.lidar_row for e in others], pa.int64())
    items: list[plots.BevBox] = [(event_xy, "event", event.describe())]
    items += [b for _, b in sorted(gt_near, key=lambda t: t[0])] + gt_far
    items += [(xy, "lidar", "") for xy in _footprints(_boxes(kept), ego_SE3_global)]
    items += [(xy, "fused", "")
              for xy in _footprints(_boxes(lidar.take(rows)), ego_SE3_global)]
    half = float(np.clip(np.abs(centre).max() + 10.0, 20.0, 60.0))
    return plots.bev(items, f"{event.kind}: {event.describe()}", half_range_m=half,
                     focus_xy=(float(centre[0]), float(centre[1])))


def _nearest_gt(event_xyz: NDArrayF64, gt: pa.Table, gt_cls: list[str]) -> str:
    if gt.num_rows == 0:
        return "no GT in the sample"
    xy = np.column_stack([gt.column("tx_m").to_numpy(), gt.column("ty_m").to_numpy()])
    d = np.hypot(xy[:, 0] - event_xyz[0], xy[:, 1] - event_xyz[1])
    i = int(np.argmin(d))
    return f"nearest GT: {gt_cls[i]} at {d[i]:.1f} m"


def build_gallery(
    lidar: pa.Table,
    fused_methods: Sequence[FusedMethod],
    samples: pa.Table,
    sensors: pa.Table,
    annotations: pa.Table,
    gt_class_column: str,
    dataroot: Path,
    max_examples: int = 6,
    images: bool | None = None,
) -> list[Example]:
    """The gallery examples (module docstring).

    Args:
        lidar: the LiDAR detections the methods fused.
        fused_methods: the fused methods' tables.
        samples: the dataset's ``samples`` table (ego poses).
        sensors: the dataset's ``sensors`` table (camera rows are used).
        annotations: the dataset's ``annotations`` table.
        gt_class_column: the annotations' class column of the detections' taxonomy.
        dataroot: the dataset root the image paths are relative to.
        max_examples: the most examples.
        images: whether the dataset has camera images (default: :func:`has_images`); without
            them each example is its BEV only, noted :data:`NO_IMAGES`.
    """
    if images is None:
        images = has_images(dataroot, sensors)
    found = {m.method: method_events(m.method, lidar, m.fused) for m in fused_methods}
    by_method = {m.method: m for m in fused_methods}
    cams_all = sensors.filter(pc.field("camera_intrinsic").is_valid())
    out: list[Example] = []
    for event in choose_events(list(found.values()), max_examples):
        m = by_method[event.method]
        tok = event.sample_token
        lid = _rows(lidar, "sample_token", tok)
        gt = _rows(annotations, "sample_token", tok).filter(pc.field(gt_class_column).is_valid())
        gt_cls = [str(c) for c in gt.column(gt_class_column).to_pylist()]
        sample = _rows(samples, "sample_token", tok).to_pylist()[0]
        # Rows of the events within the sample's LiDAR rows (filtering keeps the row order).
        in_sample = np.nonzero(pc.equal(lidar.column("sample_token"), tok)
                               .to_numpy(zero_copy_only=False))[0]

        def local(e: Event, in_sample: NDArrayI64 = in_sample) -> Event:
            return replace(e, lidar_row=int(np.searchsorted(in_sample, e.lidar_row)))

        ev = local(event)
        others = [local(e) for e in found[event.method].in_sample(tok)
                  if e.lidar_row != event.lidar_row]
        box = _boxes(lid.slice(ev.lidar_row, 1))
        cams = _rows(cams_all, "sample_token", tok)
        pick = _pick_camera(box, cams)
        note = ""
        png: bytes | None = None
        channel: str | None = None
        cam_layout: plots.FigureLayout | None = None
        if pick is None:
            note = "the box is in no camera image"
        elif not images:
            note = NO_IMAGES
        else:
            row = cams.slice(pick, 1).to_pylist()[0]
            channel = str(row["channel"])
            png, note, cam_layout = _camera_png(ev, others, row, dataroot, gt, gt_cls, lid,
                                                m.camera_2d)
        bev_png, bev_layout = _bev_png(ev, others, sample, gt, gt_cls, lid)
        parts = [f"{event.kind} by {event.method}: {ev.describe()}",
                 _nearest_gt(box.center_m[0], gt, gt_cls),
                 f"sample {tok}" + (f", {channel}" if channel else "")]
        if note:
            parts.append(note)
        out.append(Example(ev, "; ".join(parts) + ".", png, bev_png, channel, cam_layout,
                           bev_layout))
    return out
