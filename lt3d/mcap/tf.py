"""The transform tree of a recording: static and dynamic links, looked up at any time.

A link ``parent -> child`` holds the child's pose in the parent frame (``parent_SE3_child``, the
FrameTransform / TransformStamped convention) at one or more times. A lookup composes the links
on the path between two frames, each at the time asked:

* a static link (``/tf_static``, or a dynamic link with a single transform) is constant;
* a dynamic link is interpolated between the two transforms around the time, translation by
  linear interpolation and rotation by spherical linear interpolation (lerp + slerp); a time
  equal to a transform's timestamp gives that transform exactly (no arithmetic on it);
* before the first or after the last transform of a dynamic link the nearest segment is
  extrapolated (constant velocity) up to ``max_extrapolation_ns``, beyond that the end transform
  is held; both are counted (:attr:`TfTree.extrapolated`, :attr:`TfTree.held`).

Quaternions are scalar-first ``(w, x, y, z)`` here as everywhere in lt3d (Foxglove and ROS
write ``x, y, z, w``: the decoders reorder). Lookups are vectorised over times; a path of one
link at an exact timestamp returns the stored quaternion unchanged (same sign, same bits).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from lt3d.errors import InputError
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

#: Tolerance on ``| ||q|| - 1 |`` of a transform's rotation (as the nuScenes ingest's).
UNIT_QUATERNION_TOL = 1e-3
#: Default limit of constant-velocity extrapolation past a dynamic link's ends (1 s).
MAX_EXTRAPOLATION_NS = 1_000_000_000


def quat_multiply(a: NDArrayF64, b: NDArrayF64) -> NDArrayF64:
    """Hamilton products ``a * b`` of (..., 4) scalar-first quaternions."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: NDArrayF64) -> NDArrayF64:
    """Conjugates (the inverses of unit quaternions) of (..., 4) quaternions."""
    out = -np.asarray(q, dtype=np.float64)
    out[..., 0] = -out[..., 0]
    return out


def quat_rotate(q: NDArrayF64, v: NDArrayF64) -> NDArrayF64:
    """Rotate (..., 3) vectors by (..., 4) unit quaternions (``q v q*``)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return np.asarray(v + w * t + np.cross(u, t), dtype=np.float64)


def slerp(q0: NDArrayF64, q1: NDArrayF64, s: NDArrayF64) -> NDArrayF64:
    """Spherical linear interpolation of (N, 4) unit quaternions at fractions (N,) ``s``.

    The shorter arc is taken (``q1`` is negated where ``q0 . q1 < 0``); ``s`` outside [0, 1]
    extrapolates along the same great circle. Nearly equal rotations are lerped and normalised.
    """
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where((dot < 0)[:, None], -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-9
    safe = np.where(small, 1.0, sin)
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(small, s, np.sin(s * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    norm = np.sqrt(np.sum(q * q, axis=-1, keepdims=True))
    return np.asarray(q / norm, dtype=np.float64)


@dataclass
class _Link:
    parent: str
    static: bool
    times: list[int] = field(default_factory=list)
    trans: list[Sequence[float]] = field(default_factory=list)
    quats: list[Sequence[float]] = field(default_factory=list)
    # Filled by TfTree.finalize: sorted arrays.
    t: NDArrayI64 = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    xyz: NDArrayF64 = field(default_factory=lambda: np.zeros((0, 3)))
    wxyz: NDArrayF64 = field(default_factory=lambda: np.zeros((0, 4)))


@dataclass(frozen=True)
class LinkInfo:
    """One link of the tree, for ``lt3d mcap inspect``."""

    parent: str
    child: str
    static: bool
    count: int
    first_ns: int
    last_ns: int


class TfTree:
    """A transform tree (module docstring). Add transforms, :meth:`finalize`, then look up.

    Args:
        origin: the file the transforms come from (named in errors).
        max_extrapolation_ns: extrapolation limit past a dynamic link's ends.
    """

    def __init__(self, origin: str = "", max_extrapolation_ns: int = MAX_EXTRAPOLATION_NS) -> None:
        self.origin = origin
        self.max_extrapolation_ns = int(max_extrapolation_ns)
        self._links: dict[str, _Link] = {}  # child -> its link
        self._final = False
        #: Lookups (per link and time) extrapolated past a dynamic link's ends.
        self.extrapolated = 0
        #: Lookups held at a dynamic link's end transform (beyond the extrapolation limit).
        self.held = 0

    # -- building ------------------------------------------------------------------------
    def add(
        self,
        parent: str,
        child: str,
        time_ns: int,
        translation: Iterable[float],
        rotation_wxyz: Iterable[float],
        *,
        static: bool = False,
        where: str = "",
    ) -> None:
        """Add the pose of ``child`` in ``parent`` at ``time_ns``.

        Raises:
            InputError: an empty frame id, a frame that is its own parent, a child with two
                parents, or a translation / rotation that is not finite or not a unit quaternion
                (a zero quaternion, an unset protobuf field, is read as the identity).
        """
        parent, child = parent.lstrip("/"), child.lstrip("/")
        t = tuple(float(v) for v in translation)
        q = tuple(float(v) for v in rotation_wxyz)
        if not parent or not child or parent == child:
            raise InputError(
                f"expected a transform between two named frames, got {parent!r} -> {child!r}",
                file=self.origin, record=where, field="child_frame_id")
        if not all(map(math.isfinite, t)) or not all(map(math.isfinite, q)):
            raise InputError(f"expected a finite transform {parent} -> {child}, got "
                             f"translation {t}, rotation {q}", file=self.origin, record=where)
        norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]) if len(q) == 4 \
            else math.nan
        if norm == 0.0:
            q = (1.0, 0.0, 0.0, 0.0)
        elif abs(norm - 1.0) > UNIT_QUATERNION_TOL:
            raise InputError(
                f"expected a unit quaternion for {parent} -> {child}, got {q} (norm {norm:.6g})",
                file=self.origin, record=where, field="rotation")
        link = self._links.get(child)
        if link is None:
            link = self._links[child] = _Link(parent, static)
        elif link.parent != parent:
            raise InputError(
                f"frame {child!r} has two parents: {link.parent!r} and {parent!r}",
                file=self.origin, record=where, field="parent_frame_id")
        if static:
            link.static = True
            # A static transform replaces the previous one (latched: the last one wins).
            link.times, link.trans, link.quats = [int(time_ns)], [t], [q]
        else:
            link.times.append(int(time_ns))
            link.trans.append(t)
            link.quats.append(q)
        self._final = False

    def add_batch(self, parents: Sequence[str], children: Sequence[str], times_ns: NDArrayI64,
                  xyz: NDArrayF64, wxyz: NDArrayF64, static: NDArrayBool,
                  where: Callable[[int], str] = lambda i: "") -> None:
        """Add transforms in order, as :meth:`add` on each row in turn would (vectorised).

        Args:
            parents: (N,) parent frame ids.
            children: (N,) child frame ids.
            times_ns: (N,) their times.
            xyz: (N, 3) translations.
            wxyz: (N, 4) rotations (w, x, y, z).
            static: (N,) which rows are static transforms.
            where: row -> where it comes from (for errors).

        Raises:
            InputError: as :meth:`add`, for the first bad row.
        """
        n = len(times_ns)
        if not n:
            return
        xyz = np.asarray(xyz, dtype=np.float64).reshape(n, 3)
        wxyz = np.asarray(wxyz, dtype=np.float64).reshape(n, 4).copy()
        # Per row, in order: names, finite values, unit rotation, one parent per child.
        first_bad = n
        rows_of: dict[str, list[int]] = {}
        parent_of = {c: link.parent for c, link in self._links.items()}
        for i, (p, c) in enumerate(zip(parents, children, strict=True)):
            p, c = p.lstrip("/"), c.lstrip("/")
            if not p or not c or p == c or parent_of.setdefault(c, p) != p:
                first_bad = i
                break
            rows_of.setdefault(c, []).append(i)
        finite = np.isfinite(xyz).all(axis=1) & np.isfinite(wxyz).all(axis=1)
        norm = np.sqrt(np.sum(np.where(np.isfinite(wxyz), wxyz, 0.0) ** 2, axis=1))
        zero = norm == 0.0
        unit = zero | (np.abs(norm - 1.0) <= UNIT_QUATERNION_TOL)
        bad = np.flatnonzero(~(finite & unit))
        if len(bad) and int(bad[0]) < first_bad:
            i = int(bad[0])
            # The scalar path raises the error of this row.
            self.add(parents[i], children[i], int(times_ns[i]), xyz[i].tolist(),
                     wxyz[i].tolist(), static=bool(static[i]), where=where(i))
        if first_bad < n:
            i = first_bad
            p, c = parents[i].lstrip("/"), children[i].lstrip("/")
            if not p or not c or p == c:
                raise InputError(
                    f"expected a transform between two named frames, got {p!r} -> {c!r}",
                    file=self.origin, record=where(i), field="child_frame_id")
            raise InputError(f"frame {c!r} has two parents: {parent_of[c]!r} and {p!r}",
                             file=self.origin, record=where(i), field="parent_frame_id")
        wxyz[zero] = (1.0, 0.0, 0.0, 0.0)
        times = np.asarray(times_ns, dtype=np.int64)
        for child, ids in rows_of.items():
            idx = np.asarray(ids, dtype=np.int64)
            link = self._links.get(child)
            if link is None:
                link = self._links[child] = _Link(parents[ids[0]].lstrip("/"), False)
            st = np.flatnonzero(static[idx])
            if len(st):  # the last static transform replaces everything before it
                idx = idx[int(st[-1]):]
                link.static = True
                link.times, link.trans, link.quats = [], [], []
            link.times.extend(times[idx].tolist())
            link.trans.extend(xyz[idx].tolist())
            link.quats.extend(wxyz[idx].tolist())
        self._final = False

    def finalize(self) -> None:
        """Sort each link's transforms by time (the last of equal timestamps wins)."""
        for link in self._links.values():
            t = np.asarray(link.times, dtype=np.int64)
            order = np.argsort(t, kind="stable")
            t = t[order]
            keep = np.ones(len(t), dtype=bool)
            keep[:-1] = t[1:] != t[:-1]  # of equal times, keep the last added
            link.t = t[keep]
            link.xyz = np.asarray(link.trans, dtype=np.float64).reshape(-1, 3)[order][keep]
            link.wxyz = np.asarray(link.quats, dtype=np.float64).reshape(-1, 4)[order][keep]
        self._final = True

    # -- queries -------------------------------------------------------------------------
    @property
    def frames(self) -> set[str]:
        """Every frame named by a link."""
        out = set(self._links)
        out.update(link.parent for link in self._links.values())
        return out

    def parent(self, frame: str) -> str | None:
        """The parent of ``frame`` (None for a root or an unknown frame)."""
        link = self._links.get(frame)
        return link.parent if link is not None else None

    def is_dynamic(self, child: str) -> bool:
        """Whether the link to ``child`` from its parent changes over time."""
        link = self._links.get(child)
        return link is not None and not link.static and len(set(link.times)) > 1

    def ancestors(self, frame: str) -> list[str]:
        """``frame`` and its ancestors up to the root."""
        out = [frame]
        seen = {frame}
        while (p := self.parent(out[-1])) is not None:
            if p in seen:
                raise InputError(f"the transform tree has a cycle through frame {p!r}",
                                 file=self.origin)
            out.append(p)
            seen.add(p)
        return out

    def root(self, frame: str) -> str:
        """The root of the tree holding ``frame``."""
        return self.ancestors(frame)[-1]

    def links(self) -> list[LinkInfo]:
        """Every link, sorted by parent then child."""
        return sorted(
            (LinkInfo(link.parent, child, link.static, len(link.times), min(link.times),
                      max(link.times)) for child, link in self._links.items()),
            key=lambda i: (i.parent, i.child),
        )

    def has_path(self, target: str, source: str) -> bool:
        """Whether ``source`` and ``target`` are in the same tree (or the same frame)."""
        if source == target:
            return True
        if source not in self.frames or target not in self.frames:
            return False
        return self.root(source) == self.root(target)

    def check_path(self, target: str, source: str, what: str) -> None:
        """Raise unless there is a path between ``source`` and ``target``.

        Raises:
            InputError: naming ``source``, what it is, and the frames it does connect to.
        """
        if self.has_path(target, source):
            return
        if source not in self.frames:
            known = ", ".join(sorted(self.frames)) or "none"
            raise InputError(
                f"frame {source!r} ({what}) is unknown: no transform names it, so it has no "
                f"path to the global frame {target!r}; frames in the transform tree: {known}",
                file=self.origin, field="frame_id")
        raise InputError(
            f"frame {source!r} ({what}) has no path to the global frame {target!r}: its tree's "
            f"root is {self.root(source)!r}"
            + (f", the global frame's is {self.root(target)!r}" if target in self.frames
               else f", and no transform names {target!r}"),
            file=self.origin, field="frame_id")

    def lookup(self, target: str, source: str, times_ns: NDArrayI64 | list[int]
               ) -> tuple[NDArrayF64, NDArrayF64]:
        """``target_SE3_source`` at each time: (N, 4) quaternions (w, x, y, z), (N, 3) translations.

        Raises:
            InputError: no path between the frames (:meth:`check_path`).
        """
        if not self._final:
            self.finalize()
        times = np.asarray(times_ns, dtype=np.int64).reshape(-1)
        n = len(times)
        q = np.zeros((n, 4))
        q[:, 0] = 1.0
        t = np.zeros((n, 3))
        if source == target:
            return q, t
        self.check_path(target, source, "looked up")
        up_s = self.ancestors(source)
        up_t = self.ancestors(target)
        common = next(f for f in up_s if f in set(up_t))
        # lca_SE3_source: compose links from the common ancestor down to the source.
        q_s, t_s = self._chain(up_s[: up_s.index(common)], times)
        q_t, t_t = self._chain(up_t[: up_t.index(common)], times)
        if not up_t.index(common):
            return q_s, t_s
        # target_SE3_source = inv(lca_SE3_target) * lca_SE3_source
        qi = quat_conjugate(q_t)
        ti = -quat_rotate(qi, t_t)
        return quat_multiply(qi, q_s), ti + quat_rotate(qi, t_s)

    def _chain(self, below: list[str], times: NDArrayI64) -> tuple[NDArrayF64, NDArrayF64]:
        """``top_SE3_bottom`` for the frames ``below`` (bottom first, each a child link)."""
        q: NDArrayF64 | None = None
        t: NDArrayF64 | None = None
        for child in reversed(below):  # from the top down
            ql, tl = self._at(self._links[child], times)
            if q is None or t is None:
                q, t = ql, tl
            else:
                t = t + quat_rotate(q, tl)
                q = quat_multiply(q, ql)
        if q is None or t is None:
            n = len(times)
            q0 = np.zeros((n, 4))
            q0[:, 0] = 1.0
            return q0, np.zeros((n, 3))
        return q, t

    def _at(self, link: _Link, times: NDArrayI64) -> tuple[NDArrayF64, NDArrayF64]:
        """One link's transform at each time (module docstring)."""
        n = len(times)
        if len(link.t) == 1 or link.static:
            return (np.repeat(link.wxyz[-1:], n, axis=0), np.repeat(link.xyz[-1:], n, axis=0))
        lt = link.t
        # Segment i spans lt[i] .. lt[i + 1]; clamp to the first / last segment outside.
        i = np.clip(np.searchsorted(lt, times, side="right") - 1, 0, len(lt) - 2)
        t0 = lt[i]
        t1 = lt[i + 1]
        before = times < lt[0]
        after = times > lt[-1]
        over = np.where(before, lt[0] - times, np.where(after, times - lt[-1], 0))
        held = over > self.max_extrapolation_ns
        # Counted where the end segment moves (a link re-published unchanged is constant).
        moving = (np.any(link.xyz[i] != link.xyz[i + 1], axis=1)
                  | np.any(link.wxyz[i] != link.wxyz[i + 1], axis=1))
        self.extrapolated += int(np.count_nonzero((before | after) & ~held & moving))
        self.held += int(np.count_nonzero(held & moving))
        s = (times - t0).astype(np.float64) / (t1 - t0).astype(np.float64)
        s = np.where(held & before, 0.0, np.where(held & after, 1.0, s))
        xyz = link.xyz[i] + s[:, None] * (link.xyz[i + 1] - link.xyz[i])
        wxyz = slerp(link.wxyz[i], link.wxyz[i + 1], s)
        # Exact timestamps (and held ends) use the stored transform itself.
        j = np.searchsorted(lt, times, side="left")
        jc = np.clip(j, 0, len(lt) - 1)
        exact = lt[jc] == times
        pick = np.where(exact, jc, np.where(held & before, 0, len(lt) - 1))
        use = exact | held
        xyz[use] = link.xyz[pick[use]]
        wxyz[use] = link.wxyz[pick[use]]
        return wxyz, xyz
