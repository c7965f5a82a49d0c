"""The EM baseline against a literal per-beam EM that re-walks every beam each M-step."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mapping_reference import reference_traversal

from dynmap.mapping.em import em_static_map, fused_static_map
from dynmap.mapping.grid import CountingGrid, MapConfig


def _corridor_scans(n_scans: int = 4, seed: int = 0):
    """Walls at y = ±3.1, a person-like blob that moves along the corridor."""
    rng = np.random.default_rng(seed)
    scans = []
    for s in range(n_scans):
        origin = np.array([0.6 * s + 0.05, 0.05, 1.0])
        xs = rng.uniform(-4, 8, 40)
        wall = np.stack([xs, np.where(np.arange(40) % 2, 3.1, -3.1),
                         rng.uniform(0.1, 2.0, 40)], 1)
        blob = np.array([1.5 + 1.2 * s, 0.6, 1.0]) + rng.normal(0, 0.15, (12, 3))
        scans.append((origin, np.concatenate([wall, blob])))
    return scans


def _reference_em(scans, cfg, prior, tol, max_iterations, end_beta, beam_priors=None):
    """``beam_priors``: per scan, one π per point (the fused map's); else ``prior`` for all."""
    beams = []
    priors = []
    for s, (origin, pts) in enumerate(scans):
        for i, x in enumerate(pts):
            d = x - origin
            if math.sqrt(float(d @ d)) > cfg.max_range:
                continue
            cells, end = reference_traversal(origin, x, cfg.voxel_size)
            beams.append((cells, end))
            priors.append(prior if beam_priors is None else beam_priors[s][i])
    e = np.zeros(len(beams))

    def build(e):
        acc: dict[tuple, list[float]] = {}
        for (cells, end), ei in zip(beams, e, strict=True):
            for c in cells:
                acc.setdefault(c, [0.0, 0.0])[1] += 1.0
            ab = acc.setdefault(end, [0.0, 0.0])
            ab[0] += 1.0 - ei
            if end_beta:
                ab[1] += ei
        return acc

    acc = build(e)
    iterations = 0
    for _ in range(max_iterations):
        iterations += 1
        m = {c: a / (a + b) for c, (a, b) in acc.items()}
        e_new = np.array([pi / (pi + (1 - pi) * m[end])
                          for (_, end), pi in zip(beams, priors, strict=True)])
        change = float(np.abs(e_new - e).max())
        e = e_new
        acc = build(e)
        if change < tol:
            break
    return beams, e, iterations, acc


@pytest.mark.parametrize("end_beta", [False, True])
def test_em_matches_per_beam_reference(end_beta):
    cfg = MapConfig(voxel_size=0.5, max_range=20.0)
    scans = _corridor_scans()
    grid = CountingGrid(cfg)
    for origin, pts in scans:
        grid.insert_world(pts, origin)
    res = em_static_map(grid, prior=0.2, tol=1e-4, max_iterations=500,
                        dynamic_end_beta=end_beta)
    beams, e_ref, it_ref, acc = _reference_em(scans, cfg, 0.2, 1e-4, 500, end_beta)
    assert res.converged and res.iterations == it_ref
    cells = res.grid.to_cells()
    got = {tuple(k): (a, b) for k, a, b in zip(cells.keys.tolist(), cells.alpha, cells.beta,
                                                strict=True)}
    assert set(got) == set(acc)
    for c, (a, b) in acc.items():
        assert got[c] == pytest.approx((a, b), abs=1e-4), c
    ends = np.concatenate([pts for _, pts in scans])
    assert np.allclose(res.beam_probabilities(ends), e_ref, atol=1e-5)


def test_em_removes_more_than_all_static_and_keeps_unseen_through_walls():
    cfg = MapConfig(voxel_size=0.5, max_range=20.0)
    grid = CountingGrid(cfg)
    for origin, pts in _corridor_scans(6, seed=3):
        grid.insert_world(pts, origin)
    res = em_static_map(grid, prior=0.1)
    all_static = {tuple(k) for k in grid.static_cells().keys.tolist()}
    em_static = {tuple(k) for k in res.grid.static_cells().keys.tolist()}
    assert em_static <= all_static  # EM only lowers m
    assert len(em_static) < len(all_static)
    # Cells no beam ever passed through keep m = 1 with the original update.
    c = res.grid.to_cells()
    never_passed = (c.alpha > 0) & (grid.to_cells().beta == 0)
    assert never_passed.any() and np.allclose(c.reflectance[never_passed], 1.0)
    assert res.max_change[-1] < 1e-4 and np.all(np.diff(res.max_change) <= 1e-12)


def test_em_iteration_limit_and_bad_input():
    grid = CountingGrid(MapConfig(voxel_size=0.5, max_range=20.0))
    for origin, pts in _corridor_scans():
        grid.insert_world(pts, origin)
    res = em_static_map(grid, max_iterations=1, tol=1e-12)
    assert res.iterations == 1 and not res.converged
    with pytest.raises(ValueError, match="prior"):
        em_static_map(grid, prior=1.0)
    with pytest.raises(ValueError, match="tol"):
        em_static_map(grid, tol=0.0)
    with pytest.raises(ValueError, match="max_iterations"):
        em_static_map(grid, max_iterations=0)
    weighted = CountingGrid(MapConfig(voxel_size=0.5))
    weighted.insert_world([[2.0, 0.0, 0.0]], [0.0, 0.0, 0.0], p=[0.3])
    with pytest.raises(ValueError, match="p = 0"):
        em_static_map(weighted)
    with pytest.raises(TypeError):
        em_static_map("grid")


def test_em_on_empty_map():
    res = em_static_map(CountingGrid())
    assert res.converged and res.iterations == 1 and len(res.grid.static_cells()) == 0


def test_fused_matches_per_beam_reference_with_the_network_prior():
    """The fused map is EM with π = (1 - p) π_static + p π_movable per beam: checked against
    the literal per-beam EM where every beam of a cell has the same p (the blob's points
    p = 0.9, the walls' 0)."""
    cfg = MapConfig(voxel_size=0.5, max_range=20.0)
    scans = _corridor_scans()
    p_of = [np.r_[np.zeros(40), np.full(12, 0.9)] for _ in scans]
    grid = CountingGrid(cfg)
    tracked = CountingGrid(cfg.model_copy(update={"track_probability": True}))
    for (origin, pts), p in zip(scans, p_of, strict=True):
        grid.insert_world(pts, origin)
        tracked.insert_world(pts, origin, p=p)
    res = fused_static_map(grid, tracked, static_prior=0.1, movable_prior=0.6, tol=1e-4,
                           max_iterations=500)
    priors = [(1 - p) * 0.1 + p * 0.6 for p in p_of]
    beams, e_ref, it_ref, acc = _reference_em(scans, cfg, None, 1e-4, 500, False, priors)
    assert res.converged and res.iterations == it_ref
    cells = res.grid.to_cells()
    got = {tuple(k): (a, b) for k, a, b in zip(cells.keys.tolist(), cells.alpha, cells.beta,
                                                strict=True)}
    assert set(got) == set(acc)
    for c, (a, b) in acc.items():
        assert got[c] == pytest.approx((a, b), abs=1e-4), c
    ends = np.concatenate([pts for _, pts in scans])
    assert np.allclose(res.beam_probabilities(ends), e_ref, atol=1e-5)
    # the network's prior removes more of the moving blob than plain EM, the walls alike
    plain = em_static_map(grid, prior=0.1, tol=1e-4, max_iterations=500)
    blob = np.concatenate([pts[40:] for _, pts in scans])
    fused_m = res.grid.lookup(blob).reflectance
    plain_m = plain.grid.lookup(blob).reflectance
    assert (fused_m <= plain_m + 1e-6).all() and (fused_m < plain_m - 1e-3).any()
    with pytest.raises(ValueError, match="track p"):
        fused_static_map(grid, grid)
    with pytest.raises(ValueError, match="movable_prior"):
        fused_static_map(grid, tracked, movable_prior=1.0)
