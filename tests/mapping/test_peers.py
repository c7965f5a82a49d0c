"""OctoMap and DUFOMap wrappers: their output as static cells on our grid."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.mapping.grid import pack_keys


def _wall_scene():
    ys, zs = np.meshgrid(np.arange(-4, 4, 0.1), np.arange(-1, 2, 0.1))
    wall = np.stack([np.full(ys.size, 10.05), ys.ravel(), zs.ravel()], 1)
    yc, zc = np.meshgrid(np.arange(-1, 1, 0.1), np.arange(-0.5, 0.5, 0.1))
    car = np.stack([np.full(yc.size, 5.05), yc.ravel(), zc.ravel()], 1)
    poses = []
    for i in range(3):
        T = np.eye(4)
        T[1, 3] = 0.3 * i
        poses.append(T)
    return wall, car, [np.concatenate([wall, car]), wall, wall], poses


def _cells(points, v=0.25):
    return np.unique(np.floor(points / v).astype(np.int64), axis=0)


def _share_in(query, keys):
    return float(np.isin(pack_keys(query), pack_keys(keys)).mean())


def test_octomap_cells_align_with_ours():
    pytest.importorskip("pyoctomap")
    from dynmap.mapping.peers import OctoMapPeer

    rng = np.random.default_rng(0)
    cells = np.unique(rng.integers(-20, 20, (200, 3)), axis=0)
    cells = cells[np.abs(cells).max(axis=1) > 4]  # keep points away from the sensor
    peer = OctoMapPeer(0.25)
    peer.insert((cells + 0.5) * 0.25, [0.01, 0.02, 0.03])
    fast = peer.static_cells([(cells + 0.5) * 0.25])
    slow = peer.static_cells()
    assert np.array_equal(fast, slow)
    assert _share_in(cells, fast) > 0.95  # almost every hit cell is occupied
    assert _share_in(fast, cells) == 1.0  # and only hit cells are
    assert peer.memory_bytes > 0 and len(peer.insert_seconds) == 1


def test_octomap_max_range_beams_are_free_only():
    pytest.importorskip("pyoctomap")
    from dynmap.mapping.peers import OctoMapPeer

    peer = OctoMapPeer(0.25, max_range=5.0)
    pts = np.array([[3.1, 0.1, 0.1], [8.1, 0.1, 0.1]])
    peer.insert(pts, [0.0, 0.0, 0.0], no_return_dirs=[[0.0, 1.0, 0.0]])
    occ = peer.static_cells([pts])
    assert occ.tolist() == [[12, 0, 0]]
    with pytest.raises(ValueError, match="max_range"):
        OctoMapPeer(0.25).insert(pts, [0, 0, 0], no_return_dirs=[[0.0, 1.0, 0.0]])
    # A shorter range for no-return beams: free up to it, unknown beyond.
    short = OctoMapPeer(0.25, max_range=20.0, no_return_range=5.0)
    short.insert(pts, [0.0, 0.0, 0.0], no_return_dirs=[[0.0, 1.0, 0.0]])
    probe = np.array([[0.125, 3.125, 0.125], [0.125, 10.125, 0.125], [0.125, 3.125, 5.125]])
    assert short._tree.getLabels(probe).tolist() == [0, -1, -1]
    assert short.static_cells([pts]).tolist() == [[12, 0, 0], [32, 0, 0]]


def test_octomap_keeps_and_dufomap_removes_a_vanished_object():
    pytest.importorskip("pyoctomap")
    pytest.importorskip("dufomap")
    from dynmap.mapping.peers import DufoMapPeer, OctoMapPeer

    wall, car, scans, poses = _wall_scene()
    om = OctoMapPeer(0.25)
    du = DufoMapPeer(0.25, num_threads=1)  # one thread: the same cells on every run
    for pts, T in zip(scans, poses, strict=True):
        om.insert(pts, T[:3, 3])
        du.insert(pts, T)
    om_cells = om.static_cells(scans)
    du_cells = du.static_cells(scans, poses)
    assert _share_in(_cells(wall), om_cells) > 0.9
    assert _share_in(_cells(wall), du_cells) > 0.9
    # Seen once, then seen through twice: OctoMap's log-odds still say occupied, DUFOMap
    # calls the space it later saw through void and the points in it dynamic.
    assert _share_in(_cells(car), om_cells) > 0.9
    assert _share_in(_cells(car), du_cells) < 0.5
    labels = du.dynamic_labels(scans[0], poses[0])
    assert labels[len(wall):].mean() > 0.5 and labels[:len(wall)].mean() < 0.05
    with pytest.raises(RuntimeError, match="finished"):
        du.insert(wall, poses[0])


def test_peer_input_checks():
    pytest.importorskip("pyoctomap")
    from dynmap.mapping.peers import OctoMapPeer

    with pytest.raises(ValueError, match="NaN"):
        OctoMapPeer().insert(np.array([[np.nan, 0.0, 0.0]]), [0, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        OctoMapPeer().insert(np.zeros((2, 2)), [0, 0, 0])
