"""Slow, obviously-correct references for the mapping tests (exact rational arithmetic)."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import numpy as np


def _floor_div(x: Fraction, v: Fraction) -> int:
    return math.floor(x / v)


def reference_traversal(origin, end, voxel_size, entries: list | None = None
                        ) -> tuple[list[tuple[int, int, int]], tuple]:
    """Traversed cells (in order) and end cell of one segment, computed exactly (``entries``,
    if given, receives the parameter t in [0, 1) at which the segment enters each).

    Every float is converted to the rational number it represents. The segment is cut at
    every parameter t in (0, 1) where some coordinate lies on a cell face; each piece between
    consecutive cuts has positive length and lies in one cell, found from the piece's midpoint.
    The traversed cells are those pieces' cells except the cell containing the end point.
    """
    o = [Fraction(float(x)) for x in origin]
    e = [Fraction(float(x)) for x in end]
    v = Fraction(float(voxel_size))
    d = [e[a] - o[a] for a in range(3)]
    cuts = {Fraction(0), Fraction(1)}
    for a in range(3):
        if d[a] == 0:
            continue
        lo, hi = min(o[a], e[a]), max(o[a], e[a])
        for k in range(math.ceil(lo / v), math.floor(hi / v) + 1):
            t = (k * v - o[a]) / d[a]
            if 0 < t < 1:
                cuts.add(t)
    ts = sorted(cuts)
    end_cell = tuple(_floor_div(e[a], v) for a in range(3))
    cells: list[tuple[int, int, int]] = []
    starts: list[Fraction] = []
    for t0, t1 in zip(ts[:-1], ts[1:], strict=True):
        mid = (t0 + t1) / 2
        c = tuple(_floor_div(o[a] + mid * d[a], v) for a in range(3))
        if not cells or cells[-1] != c:
            cells.append(c)
            starts.append(t0)
    if entries is not None:
        entries.extend(t for c, t in zip(cells, starts, strict=True) if c != end_cell)
    return [c for c in cells if c != end_cell], end_cell


def reference_alpha_beta(segments, voxel_size, shielded=frozenset(), free=None):
    """Accumulate eqs. 2-4 in a dict from (origin, end, p, hit) tuples.

    Cells in ``shielded`` get no beta from pass-throughs (hit precedence); ``free`` (one
    value per segment, or None) is the fraction of each hit segment, from its origin, that
    clears: a cell the segment enters at t >= free gets no beta (surface margin).
    Returns dict cell -> [alpha, beta] (float64).
    """
    acc: dict[tuple, list[float]] = {}
    for k, (origin, end, p, hit) in enumerate(segments):
        entries: list[Fraction] = []
        cells, end_cell = reference_traversal(origin, end, voxel_size, entries)
        limit = Fraction(float(free[k])) if free is not None and hit else None
        for c, t in zip(cells, entries, strict=True):
            if limit is not None and t >= limit:
                break
            if c not in shielded:
                acc.setdefault(c, [0.0, 0.0])[1] += 1.0
        if hit:
            ab = acc.setdefault(end_cell, [0.0, 0.0])
            ab[0] += 1.0 - float(p)
            ab[1] += float(p)
    return acc


def clipped_end(origin, point, max_range):
    """The kernel's float64 formula for a beam cut at ``max_range``."""
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(point, dtype=np.float64) - o
    dist = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    s = max_range / dist
    return np.array([o[0] + d[0] * s, o[1] + d[1] * s, o[2] + d[2] * s])


def plain_free_fraction(e, n, margin):
    """The surface margin's clearing fraction of a beam from the origin to ``e`` (relative
    to the origin) on a surface of normal ``n`` (None or zero/NaN: horizontal), by hand."""
    dist = abs(float(e[2]))
    if n is not None:
        length = math.sqrt(sum(float(c) ** 2 for c in n))
        if math.isfinite(length) and length > 1e-9:
            dist = abs(sum(float(a) * float(b) for a, b in zip(e, n, strict=True))) / length
    if dist == 0.0:
        return 0.0
    return float(np.float32(min(max(1.0 - margin / dist, 0.0), 1.0)))


def reference_map(origin, points, p, config, no_return_dirs=(), normals=None):
    """dict cell -> [alpha, beta, sum_p, end_count] for one scan in the world frame, applying
    the map's beam rules (min_range, max_range, far points, no-return directions, the surface
    margin with ``normals``, hit precedence with inflation) with loops."""
    o = np.asarray(origin, dtype=np.float64)
    segs = []
    free = []
    stats: dict[tuple, list[float]] = {}
    for k, (x, pp) in enumerate(zip(np.asarray(points, dtype=np.float64), p, strict=True)):
        d = x - o
        dist = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        if dist * dist < config.min_range ** 2:
            continue
        if dist * dist > config.max_range ** 2:
            if config.far_points_as_max_range:
                segs.append((o, clipped_end(o, x, config.max_range), 0.0, False))
                free.append(1.0)
            continue
        segs.append((o, x, float(np.float32(pp)), True))
        free.append(plain_free_fraction(d, None if normals is None else normals[k],
                                        config.surface_margin)
                    if config.surface_margin > 0 else 1.0)
    if config.insert_no_return_beams:
        reach = config.max_range if config.no_return_range is None else config.no_return_range
        for u in no_return_dirs:
            u = np.asarray(u, dtype=np.float64)
            segs.append((o, o + u * reach, 0.0, False))
            free.append(1.0)
    shielded = set()
    if config.hit_precedence:
        r = config.hit_inflation
        for _, end, _, hit in segs:
            if hit:
                c = [math.floor(Fraction(float(end[a])) / Fraction(config.voxel_size))
                     for a in range(3)]
                shielded.update(itertools.product(*[range(x - r, x + r + 1) for x in c]))
    ab = reference_alpha_beta(segs, config.voxel_size, shielded, free)
    for _, end, pp, hit in segs:
        if hit:
            c = tuple(math.floor(Fraction(float(end[a])) / Fraction(config.voxel_size))
                      for a in range(3))
            s = stats.setdefault(c, [0.0, 0.0])
            s[0] += pp
            s[1] += 1.0
    return {c: [v[0], v[1], *stats.get(c, [0.0, 0.0])] for c, v in ab.items()}


def cells_dict(cells):
    """GridCells -> dict cell -> [alpha, beta, sum_p, end_count]."""
    out = {}
    for i, k in enumerate(cells.keys.tolist()):
        out[tuple(k)] = [float(cells.alpha[i]), float(cells.beta[i]),
                         float(cells.sum_p[i]) if cells.sum_p is not None else 0.0,
                         float(cells.end_count[i]) if cells.end_count is not None else 0.0]
    return out


def assert_same_map(got: dict, ref: dict, with_p: bool = True, atol: float = 1e-5):
    assert set(got) == set(ref), (len(set(got) - set(ref)), len(set(ref) - set(got)))
    n = 4 if with_p else 2
    for c, r in ref.items():
        assert np.allclose(got[c][:n], r[:n], atol=atol), (c, got[c], r)
