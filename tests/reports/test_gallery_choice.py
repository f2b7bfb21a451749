"""The gallery's events and choice, as columns, equal the rule written over Python objects."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import pytest

from lt3d.reports.gallery import (
    KINDS,
    MIN_SCORE,
    SUPPRESS_RATIO,
    Event,
    choose_events,
    find_events,
    method_events,
)


def _tables(seed: int, n: int) -> tuple[pa.Table, pa.Table]:
    """LiDAR rows over a few samples; the fused table drops, relabels and rescales some."""
    rng = np.random.default_rng(seed)
    tokens = np.array([f"{t:032x}" for t in rng.integers(0, 2**60, 7)])
    classes = np.array(["car", "truck", "adult", "stroller"])
    cols = {
        "sample_token": tokens[rng.integers(0, len(tokens), n)],
        "tx_m": rng.normal(0, 20, n).round(2), "ty_m": rng.normal(0, 20, n).round(2),
        "tz_m": np.ones(n), "length_m": np.full(n, 4.0), "width_m": np.full(n, 2.0),
        "height_m": np.full(n, 1.5),
        "class_name": classes[rng.integers(0, len(classes), n)],
        "score": rng.choice([0.2, 0.5, 0.9, rng.uniform()], n),  # ties in score on purpose
    }
    lidar = pa.table(cols)
    keep = rng.random(n) > 0.2
    fused_cls = np.where(rng.random(n) < 0.2, classes[rng.integers(0, len(classes), n)],
                         cols["class_name"])
    fused_score = cols["score"] * np.where(rng.random(n) < 0.3, 0.3, 1.0)
    fused = pa.table({**{k: np.asarray(v)[keep] for k, v in cols.items()},
                      "class_name": fused_cls[keep], "score": fused_score[keep]})
    return lidar, fused


def _events_by_objects(method: str, lidar: pa.Table, fused: pa.Table) -> list[Event]:
    """The rule of the module docstring, one LiDAR row at a time."""
    keys = ["sample_token", "tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m"]
    match = {tuple(r[k] for k in keys): r for r in fused.to_pylist()}
    out: dict[str, list[Event]] = {k: [] for k in KINDS}
    for i, r in enumerate(lidar.to_pylist()):
        f = match.get(tuple(r[k] for k in keys))
        if f is None:
            out["dropped"].append(Event(method, "dropped", r["sample_token"], i,
                                        r["class_name"], r["score"], None, float("nan")))
        elif f["class_name"] != r["class_name"]:
            out["relabelled"].append(Event(method, "relabelled", r["sample_token"], i,
                                           r["class_name"], r["score"], f["class_name"],
                                           f["score"]))
        elif r["score"] >= MIN_SCORE and f["score"] <= SUPPRESS_RATIO * r["score"]:
            out["suppressed"].append(Event(method, "suppressed", r["sample_token"], i,
                                           r["class_name"], r["score"], f["class_name"],
                                           f["score"]))
    return [e for k in KINDS for e in out[k]]


def _choose_by_objects(events: Sequence[Event], most: int) -> list[Event]:
    queues = []
    for kind in KINDS:
        for m in sorted({e.method for e in events}):
            q = sorted((e for e in events if e.kind == kind and e.method == m),
                       key=lambda e: (-e.lidar_score, e.sample_token, e.lidar_row))
            if q:
                queues.append(q)
    chosen: list[Event] = []
    used: set[str] = set()
    while len(chosen) < most and any(queues):
        for q in queues:
            while q and q[0].sample_token in used:
                q.pop(0)
            if q and len(chosen) < most:
                chosen.append(q.pop(0))
                used.add(chosen[-1].sample_token)
    return chosen


def _same(a: Sequence[Event], b: Sequence[Event]) -> bool:
    def key(e: Event) -> tuple[object, ...]:
        return (e.method, e.kind, e.sample_token, e.lidar_row, e.lidar_class, e.lidar_score,
                e.fused_class, None if np.isnan(e.fused_score) else e.fused_score)
    return [key(e) for e in a] == [key(e) for e in b]


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("most", [1, 4, 6, 50])
def test_columns_give_the_objects_rule(seed: int, most: int) -> None:
    lidar, fused_a = _tables(seed, 300)
    _, fused_b = _tables(seed + 10, 300)
    fused_b = fused_b.slice(0, 200)
    want_events = (_events_by_objects("mmlf", lidar, fused_a)
                   + _events_by_objects("mmf", lidar, fused_b))
    assert want_events  # the tables make events of every kind
    assert {e.kind for e in want_events} == set(KINDS)
    got_events = find_events("mmlf", lidar, fused_a) + find_events("mmf", lidar, fused_b)
    assert _same(got_events, want_events)
    chosen = choose_events([method_events("mmlf", lidar, fused_a),
                            method_events("mmf", lidar, fused_b)], most)
    assert _same(chosen, _choose_by_objects(want_events, most))
    assert len({e.sample_token for e in chosen}) == len(chosen)  # one per sample


def test_events_in_one_sample() -> None:
    lidar, fused = _tables(5, 200)
    me = method_events("mmlf", lidar, fused)
    tok = str(lidar.column("sample_token")[0])
    want = [e for e in _events_by_objects("mmlf", lidar, fused) if e.sample_token == tok]
    assert want and _same(me.in_sample(tok), want)
