"""The EM baseline: Hähnel et al., "Map building with mobile robots in dynamic environments"
(ICRA 2003), as restated in METHOD.md §4.

Instead of a learned probability ``p`` per beam, EM estimates a hidden variable ``c`` per beam
(1 = reflected by a dynamic object) from all scans together.

Model (METHOD.md §4; the original paper could not be consulted here, so this follows the
derivation written down there). A beam that ends in cell ``k`` after passing cells
``1 … k-1``:

* static (c = 0, prior 1 - π): passes each traversed cell with probability ``1 - m_j`` and is
  reflected at the end cell with probability ``m_k``;
* dynamic (c = 1, prior π): passes the traversed cells the same way and is stopped by an
  object that appears with probability π.

The factor of the traversed cells, ``∏_j (1 - m_j)``, is common to both and cancels in Bayes'
rule, which gives the **E-step**

    e = P(c = 1 | z, m) = π / (π + (1 - π) m_k) = [1 + (1/π - 1) m_k]^-1.

**M-step**: recompute the counting map (eqs. 2-4 with ``p`` replaced by ``e``):
``β_j += 1`` for every traversed cell of every beam, ``α_k += 1 - e`` at each beam's end cell,
and ``β_k += e`` there only in the paper's variant (``dynamic_end_beta=True``); the original
gives a dynamic beam's end cell no β. Start with ``e = 0`` (the all-static map) and iterate
until the largest change of any ``e`` falls below ``tol``.

Implementation (exact, not an approximation). Two facts make the iteration cheap:

1. the traversal counts ``β_j += 1`` do not depend on ``e``, so they are computed once: they
   are the β of the all-static map (``p = 0``); maximum-range beams contribute only here;
2. ``e`` of a beam depends on nothing but the reflectance of its end cell, so all beams that
   end in the same cell share one ``e``. With ``n_k`` beams ending in cell k (the α of the
   all-static map) the M-step is ``α_k = n_k (1 - e_k)``, ``β_k = β_trav_k (+ n_k e_k)``.

So EM over all beams of all scans is a per-cell fixed-point iteration on the all-static map:
neither the per-beam end cells nor their traversals need to be stored or re-walked, and memory
is that of one map. The tests compare this with a literal per-beam EM that re-walks every beam
in every M-step.

Convergence: from the all-static start m only falls. Cells that many beams pass through drift
towards e = 1, m = 0, a fixed point the original update approaches slowly (the change shrinks
about like 1/iteration), so ``tol`` = 1e-4 takes on the order of 100 rounds; check
``converged``.

Default: the original update (no β at the end of dynamic beams). The baseline stands for
Hähnel et al. as published; the paper's ``β_k += p`` is an adaptation for learned
probabilities, and keeping the baseline original lets a comparison separate the effect of the
probability source from the update rule. The variant is one flag away.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynmap.mapping.grid import CountingGrid

__all__ = ["EMResult", "em_static_map", "fused_static_map"]


@dataclass(frozen=True)
class EMResult:
    """Outcome of :func:`em_static_map`.

    Attributes:
        grid: the map after the last M-step (α, β float32); its ``static_cells()`` is the
            EM static map.
        iterations: E/M rounds run (each one E-step then one M-step).
        converged: whether the largest change of e fell below ``tol``.
        max_change: (iterations,) float64 largest |Δe| of each round.
        prior: π used (the static prior for :func:`fused_static_map`).
        dynamic_end_beta: whether dynamic beams added e to their end cell's β.
    """

    grid: CountingGrid
    iterations: int
    converged: bool
    max_change: np.ndarray
    prior: float
    dynamic_end_beta: bool
    _e_flat: np.ndarray

    def beam_probabilities(self, points_world) -> np.ndarray:
        """(N,) float32 final e of beams ending at (N, 3) world points; NaN where no beam of
        the input map ended in that cell (e.g. a point farther than max_range)."""
        grid = self.grid
        pts = np.asarray(points_world, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_world must have shape (N, 3), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError("points_world contains NaN or infinite coordinates")
        keys = np.floor(pts / grid.voxel_size).astype(np.int64)
        blk = keys >> (grid.block_size.bit_length() - 1)
        inside = ((blk >= -(1 << 20)) & (blk < (1 << 20))).all(axis=1)
        idx = np.full(len(pts), -1, dtype=np.int64)
        idx[inside] = grid._flat_index(keys[inside])
        out = np.full(len(pts), np.nan, dtype=np.float32)
        ok = idx >= 0
        out[ok] = self._e_flat[idx[ok]]
        return out


def em_static_map(static_map: CountingGrid, prior: float = 0.1, tol: float = 1e-4,
                  max_iterations: int = 100, dynamic_end_beta: bool = False) -> EMResult:
    """Run Hähnel et al.'s EM on the all-static map of a sequence (see the module docstring).

    Args:
        static_map: the map of all scans built with ``p = 0`` (``insert_scan(..., p=None)``),
            maximum-range beams included as configured. Its α must be whole numbers (end
            counts) and β whole numbers (traversal counts).
        prior: π, the prior probability that a beam is reflected by a dynamic object, in (0, 1).
        tol: stop when the largest change of any beam's e is below this.
        max_iterations: stop after this many E/M rounds at the latest.
        dynamic_end_beta: False (default, the original): a dynamic beam adds nothing to its end
            cell's β; True (the paper's variant): it adds e.

    Returns:
        the final map, the number of rounds and whether they converged.

    Raises:
        ValueError: prior outside (0, 1), tol ≤ 0, max_iterations < 1, or a map whose counts
            are not whole numbers (not built with p = 0).
    """
    if not 0.0 < prior < 1.0:
        raise ValueError(f"prior must lie in (0, 1), got {prior}")
    return _em(static_map, lambda ends: float(prior), float(prior), tol, max_iterations,
               dynamic_end_beta)


def fused_static_map(static_map: CountingGrid, probability_map: CountingGrid,
                     static_prior: float = 0.1, movable_prior: float = 0.5,
                     tol: float = 1e-4, max_iterations: int = 100) -> EMResult:
    """EM whose prior comes from the network: the map of the *moving* objective.

    Hähnel et al.'s EM (:func:`em_static_map`) asks of every beam whether the scans' own
    evidence (other beams passing through its end cell, a low m) says that it hit something
    that was not there at other times. Here the prior π of that question is not one number
    but follows the network's probability that the beam hit a movable object: a cell whose
    end points have mean predicted p̄ gets

        π = (1 - p̄) · static_prior + p̄ · movable_prior,

    so a beam on a car is quickly judged dynamic *where pass-throughs contradict it*, while a
    beam on a wall needs much more contrary evidence; a parked car that no beam ever passed
    through keeps m = 1 whatever π (with the original update its cells get no β from
    dynamic beams), so it stays in the map. One prior per cell (the mean p of the points
    that ended there) keeps EM a per-cell iteration without per-beam storage; it equals a
    per-beam prior where the beams of a cell agree on p.

    Args:
        static_map: the all-static map (p = 0), as for :func:`em_static_map`.
        probability_map: a map of the same scans with ``track_probability`` on (the dynmap
            map), from which each end cell's p̄ is read (same voxel size; cells it does not
            hold get ``static_prior``).
        static_prior, movable_prior: π at p̄ = 0 and at p̄ = 1, in (0, 1).
        tol, max_iterations: as for :func:`em_static_map`.

    Raises:
        ValueError: priors outside (0, 1), a probability map without tracked p or of another
            voxel size, and what :func:`em_static_map` raises.
    """
    for name, v in (("static_prior", static_prior), ("movable_prior", movable_prior)):
        if not 0.0 < v < 1.0:
            raise ValueError(f"{name} must lie in (0, 1), got {v}")
    if not probability_map.config.track_probability:
        raise ValueError("probability_map must track p (MapConfig.track_probability)")
    if probability_map.voxel_size != static_map.voxel_size:
        raise ValueError(f"probability_map has voxel size {probability_map.voxel_size}, the "
                         f"static map {static_map.voxel_size}")

    def priors(ends: np.ndarray) -> np.ndarray:
        keys = static_map._cells_at(ends, sort=False).keys
        idx = probability_map._flat_index(keys)
        p_mean = np.zeros(len(ends))
        ok = idx >= 0
        count = probability_map._end_count[idx[ok]].astype(np.float64)
        total = probability_map._sum_p[idx[ok]].astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            p_mean[ok] = np.where(count > 0, total / count, 0.0)
        p_mean = np.clip(p_mean, 0.0, 1.0)
        return (1.0 - p_mean) * static_prior + p_mean * movable_prior

    return _em(static_map, priors, float(static_prior), tol, max_iterations, False)


def _em(static_map: CountingGrid, priors, prior_record: float, tol: float,
        max_iterations: int, dynamic_end_beta: bool) -> EMResult:
    """The per-cell EM iteration; ``priors(ends)`` gives π per end cell (flat indices) or
    one π for all."""
    if not tol > 0.0:
        raise ValueError(f"tol must be positive, got {tol}")
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be at least 1, got {max_iterations}")
    if not isinstance(static_map, CountingGrid):
        raise TypeError(f"static_map must be a CountingGrid, got {type(static_map).__name__}")
    used = static_map.num_blocks * static_map._ncell
    n_end = static_map._alpha[:used].astype(np.float64)
    beta_trav = static_map._beta[:used].astype(np.float64)
    if not (np.array_equal(n_end, np.round(n_end)) and np.array_equal(beta_trav,
                                                                       np.round(beta_trav))):
        raise ValueError("static_map must be the all-static map (built with p = 0): its alpha "
                         "and beta are not whole numbers")
    ends = np.flatnonzero(n_end > 0)
    n = n_end[ends]
    bt = beta_trav[ends]
    m = n / (n + bt)
    e = np.zeros_like(m)
    alpha, beta = n, bt
    history = []
    converged = False
    odds = 1.0 / np.asarray(priors(ends), dtype=np.float64) - 1.0
    for _ in range(max_iterations):
        e_new = 1.0 / (1.0 + odds * m)                      # E-step
        change = float(np.abs(e_new - e).max()) if len(e) else 0.0
        e = e_new
        alpha = n * (1.0 - e)                               # M-step
        beta = bt + n * e if dynamic_end_beta else bt
        m = alpha / (alpha + beta)
        history.append(change)
        if change < tol:
            converged = True
            break
    grid = static_map.copy()
    # copy() keeps block order, so flat indices of the input are valid in the result.
    grid._alpha[ends] = alpha.astype(np.float32)
    if dynamic_end_beta:
        grid._beta[ends] = beta.astype(np.float32)
    e_flat = np.full(grid._alpha.shape, np.nan, dtype=np.float32)
    e_flat[ends] = e.astype(np.float32)
    return EMResult(grid, len(history), converged, np.asarray(history, dtype=np.float64),
                    prior_record, bool(dynamic_end_beta), e_flat)
