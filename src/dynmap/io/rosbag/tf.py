"""TF edges over time: compose ``parent → child`` transforms along a frame chain and look
poses up at given stamps (linear translation, slerp of the rotation, or the nearest sample;
no extrapolation beyond a tolerance)."""

from __future__ import annotations

import numpy as np

from dynmap.geometry import rigid, slerp


class TransformBuffer:
    """TF edges (``parent → child`` poses of the child in the parent) over time.

    ``add`` samples, then :meth:`lookup` composes the chain from a world frame down to a
    frame at given times. Static edges hold one transform for all times.
    """

    def __init__(self) -> None:
        self._samples: dict[str, tuple[str, list[int], list[np.ndarray]]] = {}
        self._static: dict[str, tuple[str, np.ndarray]] = {}
        self._final: dict[str, tuple[str, np.ndarray, np.ndarray, np.ndarray]] | None = None

    def add(self, parent: str, child: str, stamp_ns: int, translation: np.ndarray,
            quat_xyzw: np.ndarray, static: bool = False) -> None:
        parent, child = parent.lstrip("/"), child.lstrip("/")
        if static:
            self._static[child] = (parent, np.r_[translation, quat_xyzw].astype(np.float64))
        else:
            entry = self._samples.setdefault(child, (parent, [], []))
            if entry[0] != parent:
                raise ValueError(f"TF frame {child!r} has two parents: {entry[0]!r} and "
                                 f"{parent!r}")
            entry[1].append(int(stamp_ns))
            entry[2].append(np.r_[translation, quat_xyzw].astype(np.float64))
        self._final = None

    def drop_dynamic(self, child: str) -> None:
        """Forget the time-varying samples of ``child`` (another source replaces them)."""
        self._samples.pop(child.lstrip("/"), None)
        self._final = None

    def _finalise(self) -> dict[str, tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
        if self._final is None:
            final = {}
            for child, (parent, stamps, vals) in self._samples.items():
                t = np.asarray(stamps, dtype=np.int64)
                v = np.stack(vals)
                order = np.argsort(t, kind="stable")
                final[child] = (parent, t[order], v[order, :3], v[order, 3:])
            self._final = final
        return self._final

    @property
    def frames(self) -> set[str]:
        dyn = self._finalise()
        out = set(dyn) | set(self._static)
        out |= {p for p, *_ in dyn.values()} | {p for p, _ in self._static.values()}
        return out

    def parent(self, child: str) -> str | None:
        dyn = self._finalise()
        if child in dyn:
            return dyn[child][0]
        if child in self._static:
            return self._static[child][0]
        return None

    def chain(self, frame: str, world: str | None = None) -> list[str]:
        """Frames from ``frame`` up to ``world`` (inclusive), or up to the root if None.

        Raises:
            LookupError: ``world`` is not an ancestor of ``frame``.
        """
        frame = frame.lstrip("/")
        path = [frame]
        while (world is None or path[-1] != world) and (p := self.parent(path[-1])) is not None:
            if p in path:
                raise LookupError(f"TF tree has a cycle through {p!r}")
            path.append(p)
        if world is not None and path[-1] != world:
            raise LookupError(f"no TF chain from {world!r} to {frame!r} (the chain from "
                              f"{frame!r} goes up to {' → '.join(path)}); known frames: "
                              f"{', '.join(sorted(self.frames)) or 'none'}")
        return path

    def lookup(self, frame: str, world: str | None, stamps_ns: np.ndarray,
               tolerance_s: float = 0.1, interpolation: str = "linear"
               ) -> tuple[np.ndarray, np.ndarray]:
        """Poses of ``frame`` in ``world`` at ``stamps_ns``.

        Returns:
            (M, 4, 4) float64 transforms world ← frame (identity where invalid) and (M,) bool
            valid (every time-varying edge had a sample within the tolerance).
        """
        if interpolation not in ("linear", "nearest"):
            raise ValueError(f"pose interpolation must be 'linear' or 'nearest', "
                             f"got {interpolation!r}")
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        m = len(stamps)
        path = self.chain(frame, world)
        T = np.broadcast_to(np.eye(4), (m, 4, 4)).copy()
        ok = np.ones(m, bool)
        dyn = self._finalise()
        tol = int(round(tolerance_s * 1e9))
        for child in path[:-1]:  # walk up: T_world_frame = T_root.. @ … @ T_parent_frame
            if child in dyn:
                _, times, trans, quats = dyn[child]
                E, valid = _interpolate(times, trans, quats, stamps, tol, interpolation)
                ok &= valid
            else:
                v = self._static[child][1]
                E = np.broadcast_to(rigid(v[:3], v[3:]), (m, 4, 4))
            T = E @ T
        T[~ok] = np.eye(4)
        return T, ok


def _interpolate(times: np.ndarray, trans: np.ndarray, quats: np.ndarray, stamps: np.ndarray,
                 tol: int, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """(M, 4, 4) poses of one edge at ``stamps`` [ns] from sorted samples, and (M,) valid."""
    k = len(times)
    hi = np.clip(np.searchsorted(times, stamps, side="left"), 0, k - 1)
    lo = np.clip(hi - 1, 0, k - 1)
    d_lo = np.abs(stamps - times[lo])
    d_hi = np.abs(times[hi] - stamps)
    nearest = np.where(d_lo <= d_hi, lo, hi)
    valid = np.minimum(d_lo, d_hi) <= tol
    inside = (stamps >= times[0]) & (stamps <= times[-1]) & (hi != lo)
    if mode == "nearest":
        return rigid(trans[nearest], quats[nearest]), valid
    span = (times[hi] - times[lo]).astype(np.float64)
    s = np.where(inside & (span > 0), (stamps - times[lo]) / np.where(span > 0, span, 1), 0.0)
    s = np.clip(s, 0.0, 1.0)
    t = np.where(inside[:, None], (1 - s)[:, None] * trans[lo] + s[:, None] * trans[hi],
                 trans[nearest])
    q = np.where(inside[:, None], slerp(quats[lo], quats[hi], s), quats[nearest])
    return rigid(t, q), valid
