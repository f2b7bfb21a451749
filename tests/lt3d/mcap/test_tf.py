"""The transform tree: chains, static and dynamic links, lerp + slerp, exact matches, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lt3d.errors import InputError
from lt3d.mcap.tf import TfTree, quat_multiply, quat_rotate, slerp


def yaw(a: float) -> tuple[float, float, float, float]:
    return (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))


def test_chain_of_three_static_links_composes() -> None:
    tree = TfTree()
    tree.add("base_link", "roof", 0, (1.0, 0.0, 2.0), yaw(math.pi / 2), static=True)
    tree.add("roof", "mount", 0, (0.5, 0.0, 0.0), yaw(math.pi / 2), static=True)
    tree.add("mount", "lidar", 0, (0.0, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0), static=True)
    q, t = tree.lookup("base_link", "lidar", [123])
    # roof is yawed 90 deg: the mount's +x offset points along base_link +y.
    np.testing.assert_allclose(t[0], [1.0, 0.5, 2.3], atol=1e-12)
    np.testing.assert_allclose(q[0], yaw(math.pi), atol=1e-12)
    # The inverse direction, and between two leaves through their common ancestor.
    qi, ti = tree.lookup("lidar", "base_link", [0])
    np.testing.assert_allclose(quat_rotate(q, ti) + t, [[0.0, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(np.abs(quat_multiply(q, qi))[0], [1, 0, 0, 0], atol=1e-12)
    assert tree.ancestors("lidar") == ["lidar", "mount", "roof", "base_link"]


def test_dynamic_link_interpolates_and_matches_exactly() -> None:
    tree = TfTree()
    q0 = (0.9238795325112867, 0.0, 0.0, -0.3826834323650898)  # w < 0 never occurs here
    tree.add("map", "base_link", 1000, (0.0, 0.0, 0.0), q0)
    tree.add("map", "base_link", 2000, (10.0, -4.0, 2.0), yaw(1.0))
    q, t = tree.lookup("map", "base_link", [1000, 1250, 2000])
    # Exact timestamps: the stored values themselves, bit for bit.
    assert q[0].tolist() == list(q0) and t[0].tolist() == [0.0, 0.0, 0.0]
    assert q[2].tolist() == list(yaw(1.0)) and t[2].tolist() == [10.0, -4.0, 2.0]
    np.testing.assert_allclose(t[1], [2.5, -1.0, 0.5], atol=1e-12)
    a0 = 2 * math.atan2(q0[3], q0[0])
    np.testing.assert_allclose(q[1], yaw(a0 + 0.25 * (1.0 - a0)), atol=1e-12)
    assert tree.extrapolated == 0


def test_extrapolation_then_hold() -> None:
    tree = TfTree(max_extrapolation_ns=500)
    tree.add("map", "ego", 1000, (0.0, 0.0, 0.0), yaw(0.0))
    tree.add("map", "ego", 2000, (1.0, 0.0, 0.0), yaw(0.2))
    q, t = tree.lookup("map", "ego", [900, 2400, 5000])
    np.testing.assert_allclose(t[:, 0], [-0.1, 1.4, 1.0], atol=1e-12)
    np.testing.assert_allclose(q[0], yaw(-0.02), atol=1e-12)
    np.testing.assert_allclose(q[2], yaw(0.2), atol=1e-12)
    assert (tree.extrapolated, tree.held) == (2, 1)


def test_static_link_replaced_and_single_dynamic_transform_constant() -> None:
    tree = TfTree()
    tree.add("a", "b", 0, (1.0, 0.0, 0.0), yaw(0.0), static=True)
    tree.add("a", "b", 5, (2.0, 0.0, 0.0), yaw(0.0), static=True)
    tree.add("a", "c", 10, (0.0, 3.0, 0.0), (0.0, 0.0, 0.0, 0.0))  # zero quaternion: identity
    _, t = tree.lookup("a", "b", [-100, 100])
    assert t[:, 0].tolist() == [2.0, 2.0]
    q, t = tree.lookup("a", "c", [0, 1_000_000_000_000])
    assert q.tolist() == [[1.0, 0.0, 0.0, 0.0]] * 2 and t[:, 1].tolist() == [3.0, 3.0]
    assert tree.extrapolated == 0


def test_slerp_takes_the_short_arc() -> None:
    q0 = np.array([yaw(0.1)])
    q1 = -np.array([yaw(0.3)])  # the same rotation, other sign
    np.testing.assert_allclose(slerp(q0, q1, np.array([0.5])), [yaw(0.2)], atol=1e-12)


def test_no_path_and_unknown_frame_name_the_frame() -> None:
    tree = TfTree("rec.mcap")
    tree.add("map", "base_link", 0, (0.0, 0.0, 0.0), yaw(0.0))
    tree.add("odom", "lidar", 0, (0.0, 0.0, 0.0), yaw(0.0))
    with pytest.raises(InputError, match=r"frame 'lidar' \(the LiDAR\) has no path to the "
                                         r"global frame 'map': its tree's root is 'odom'"):
        tree.check_path("map", "lidar", "the LiDAR")
    with pytest.raises(InputError, match=r"rec.mcap: .*frame 'nowhere' \(a box\) is unknown"):
        tree.check_path("map", "nowhere", "a box")
    with pytest.raises(InputError, match=r"frame 'nowhere' .* is unknown"):
        tree.lookup("map", "nowhere", [0])
    with pytest.raises(InputError, match="two parents"):
        tree.add("map", "lidar", 0, (0.0, 0.0, 0.0), yaw(0.0))
    with pytest.raises(InputError, match="unit quaternion"):
        tree.add("map", "x", 0, (0.0, 0.0, 0.0), (2.0, 0.0, 0.0, 0.0))


def _links(tree: TfTree) -> dict[str, tuple[str, bool, list[int], np.ndarray, np.ndarray]]:
    tree.finalize()
    return {c: (li.parent, li.static, li.t.tolist(), li.xyz, li.wxyz)
            for c, li in tree._links.items()}


def test_add_batch_is_add_row_by_row() -> None:
    """The ingestion adds its transforms in one batch: the same tree as one ``add`` per row
    (static links latched at their last transform, equal times the last added, zero rotations
    the identity), and the same errors."""
    rng = np.random.default_rng(4)
    rows = []
    for i in range(60):
        child = ["base_link", "lidar", "cam"][i % 3]
        parent = {"base_link": "map", "lidar": "base_link", "cam": "base_link"}[child]
        q = rng.normal(size=4)
        q = q / np.linalg.norm(q) if i % 7 else np.zeros(4)  # some unset rotations
        rows.append((parent, child, int(rng.integers(0, 20)) * 100,
                     rng.normal(size=3).tolist(), q.tolist(), child == "cam" and i % 2 == 0))
    one = TfTree()
    for p, c, t, xyz, q, st in rows:
        one.add(p, c, t, xyz, q, static=st)
    batch = TfTree()
    batch.add_batch([r[0] for r in rows], [r[1] for r in rows], np.array([r[2] for r in rows]),
                    np.array([r[3] for r in rows]), np.array([r[4] for r in rows]),
                    np.array([r[5] for r in rows]))
    a, b = _links(one), _links(batch)
    assert a.keys() == b.keys()
    for c in a:
        assert a[c][:3] == b[c][:3], c
        assert np.array_equal(a[c][3], b[c][3]) and np.array_equal(a[c][4], b[c][4]), c

    def fails(parents: list[str], children: list[str], q: list[list[float]]) -> str:
        n = len(parents)
        with pytest.raises(InputError) as err:
            TfTree("f.mcap").add_batch(parents, children, np.arange(n), np.zeros((n, 3)),
                                       np.array(q), np.zeros(n, dtype=bool),
                                       lambda i: f"/tf row {i}")
        return str(err.value)

    ident = [1.0, 0.0, 0.0, 0.0]
    assert "two parents: 'map' and 'odom'" in fails(["map", "odom"], ["base", "base"],
                                                    [ident, ident])
    assert "/tf row 1" in fails(["map", "odom"], ["base", "base"], [ident, ident])
    assert "two named frames" in fails(["map", ""], ["base", "x"], [ident, ident])
    msg = fails(["map", "map"], ["a", "b"], [ident, [2.0, 0.0, 0.0, 0.0]])
    assert "unit quaternion" in msg and "/tf row 1" in msg
