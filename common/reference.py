"""The paper's Algorithms 2-5 as literally written, for equivalence tests and benchmarks.

Kept deliberately close to the pseudocode: per-centroid loops, uniform probability, greedy
nearest-centroid tracking with ID recycling, index-space velocity per history step, a K-D tree
built for every second trajectory inside the pair loop. The only changes are units (metres, not
pixels) and that the meeting point is not rounded (rounding snapped it to a pixel). Nothing in
the pipeline uses this module; :mod:`vtwin.common.paths`, :mod:`vtwin.common.tracking`,
:mod:`vtwin.common.prediction` and :mod:`vtwin.common.collision` are the shipped versions.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from itertools import combinations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import KDTree

from vtwin.common.collision import CollisionRisk

__all__ = [
    "ReferencePipeline",
    "ReferenceTracker",
    "associate_linear",
    "associate_reference",
    "build_reference_trees",
    "collision_reference",
    "downsample_reference",
    "predict_reference",
]

FloatArray = NDArray[np.float64]


def build_reference_trees(paths: Mapping[str, ArrayLike]) -> list[tuple[str, KDTree, FloatArray]]:
    """Alg. 2, lines 1-5: a K-D tree for every non-empty path."""
    out = []
    for p, pts in paths.items():
        r = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        if len(r) > 0:
            out.append((p, KDTree(r), r))
    return out


def associate_reference(
    trees: Sequence[tuple[str, KDTree, FloatArray]], c: ArrayLike, d_path: float
) -> list[tuple[str, int]]:
    """Alg. 2, lines 6-11: ``(p, i_p)`` for every path whose nearest point is within ``d_path``."""
    out = []
    for p, tree, _ in trees:
        d_p, i_p = tree.query(np.asarray(c, dtype=np.float64))
        if d_p <= d_path:
            out.append((p, int(i_p)))
    return out


def associate_linear(
    trees: Sequence[tuple[str, KDTree, FloatArray]], c: ArrayLike, d_path: float
) -> list[tuple[str, int]]:
    """Alg. 2 by exhaustive search (the O(N) baseline the paper compares the K-D tree with)."""
    q = np.asarray(c, dtype=np.float64)
    out = []
    for p, _, r in trees:
        d = np.hypot(r[:, 0] - q[0], r[:, 1] - q[1])
        i_p = int(np.argmin(d))
        if d[i_p] <= d_path:
            out.append((p, i_p))
    return out


class ReferenceTracker:
    """Alg. 3: greedy nearest-centroid ID assignment with recycled IDs."""

    def __init__(self, d_trk: float) -> None:
        self.d_trk = d_trk
        self.active: dict[int, FloatArray] = {}
        self.tracks: dict[int, list[FloatArray]] = {}
        self.unused: list[int] = []
        self._next = 1

    def step(self, centroids: ArrayLike) -> dict[int, FloatArray]:
        """One frame; returns the active tracks ``{id: last centroid}``."""
        matched: set[int] = set()
        for c in np.asarray(centroids, dtype=np.float64).reshape(-1, 2):
            best, d_best = None, np.inf
            for v, cv in self.active.items():
                d = float(np.hypot(*(c - cv)))
                if d < d_best:
                    best, d_best = v, d
            if best is not None and d_best <= self.d_trk:
                self.active[best] = c
                self.tracks[best].append(c)
                matched.add(best)
            else:
                if self.unused:
                    self.unused.sort()
                    v_new = self.unused.pop(0)
                else:
                    v_new = self._next
                    self._next += 1
                self.tracks[v_new] = [c]
                self.active[v_new] = c
                matched.add(v_new)
        for v in [v for v in self.active if v not in matched]:
            del self.active[v]
            self.unused.append(v)
        return dict(self.active)


def downsample_reference(
    history: Sequence[Mapping[str, int]], l_samples: int, k_stride: int
) -> list[Mapping[str, int]]:
    """``Downsample(H; L, K)``: ``L`` samples every ``K`` steps, newest first (``A^(1)``)."""
    newest_first = list(history)[::-1]
    return newest_first[::k_stride][:l_samples]


def _index_to_point(r: FloatArray, i_hat: float) -> FloatArray:
    n_p = len(r)
    if 0 <= i_hat <= n_p - 1:
        point = r[int(round(i_hat))]
    elif n_p < 2:
        point = r[0]
    elif i_hat > n_p - 1:
        point = r[-1] + (i_hat - (n_p - 1)) * (r[-1] - r[-2])
    else:
        point = r[0] + i_hat * (r[1] - r[0])
    return np.asarray(point, dtype=np.float64)


def predict_reference(
    history: Sequence[Mapping[str, int]],
    paths: Mapping[str, ArrayLike],
    l_samples: int,
    k_stride: int,
    n_future: int,
) -> dict[str, FloatArray]:
    """Alg. 4: future points per consistent path, in path-index space.

    Args:
        history: per frame, oldest first, ``{path id: associated index}`` (Alg. 2's output).
        paths: ``{path id: (N_p, 2) points}``.
        l_samples, k_stride: the downsampling parameters ``L`` and ``K``.
        n_future: the number of future points ``N``.

    Returns:
        ``{path id: (n_future, 2)}`` for each path in the consistent set.
    """
    h = downsample_reference(history, l_samples, k_stride)
    if not h:
        return {}
    consistent = set(h[0])
    for a_k in h:
        consistent &= set(a_k)
    out: dict[str, FloatArray] = {}
    for p in sorted(consistent):
        idx = [a_k[p] for a_k in h]
        deltas = [idx[k - 1] - idx[k] for k in range(1, len(idx))]
        v_p = float(np.mean(deltas)) if deltas else 0.0
        i_last = idx[0]
        r = np.asarray(paths[p], dtype=np.float64)
        out[p] = np.array([_index_to_point(r, i_last + n * v_p) for n in range(1, n_future + 1)])
    return out


def _first_meeting(
    r1: FloatArray, r2: FloatArray, horizon_s: float, d: float, dt: float
) -> tuple[float, float, FloatArray, FloatArray] | None:
    """Alg. 5's inner loops for one path combination, as written: a K-D tree of ``r2``, the
    points of ``r1`` in order, the first neighbour within ``d`` whose time is within ``dt``."""
    m1, m2 = len(r1), len(r2)
    if m1 < 2 or m2 < 2:
        return None
    g1 = [((k / (m1 - 1)) * horizon_s, r1[k]) for k in range(m1)]
    g2 = [((k / (m2 - 1)) * horizon_s, r2[k]) for k in range(m2)]
    k2 = KDTree(r2)
    for t1, x1 in g1:
        for ell in k2.query_ball_point(x1, d):
            t2, x2 = g2[ell]
            if abs(t1 - t2) <= dt:
                return t1, t2, x1, x2
    return None


def _combination_hits(
    h1: Sequence[FloatArray], h2: Sequence[FloatArray], horizon_s: float, d: float, dt: float
) -> NDArray[np.bool_]:
    """``(len(h1), len(h2))``: whether each path combination meets as :func:`_first_meeting`
    decides it, for all combinations of two vehicles in one array operation."""
    out = np.zeros((len(h1), len(h2)), dtype=bool)
    i1 = [i for i, r in enumerate(h1) if len(r) >= 2]
    i2 = [j for j, r in enumerate(h2) if len(r) >= 2]
    if not i1 or not i2:
        return out

    def stack(
        h: Sequence[FloatArray], idx: list[int]
    ) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
        pts = np.concatenate([h[i] for i in idx])
        t = np.concatenate([(np.arange(len(h[i])) / (len(h[i]) - 1)) * horizon_s for i in idx])
        starts = np.cumsum([0] + [len(h[i]) for i in idx[:-1]])
        return pts, t, starts

    a, ta, sa = stack(h1, i1)
    b, tb, sb = stack(h2, i2)
    if np.any(np.maximum(a.min(0), b.min(0)) - np.minimum(a.max(0), b.max(0)) > d):
        return out  # the two vehicles' futures are more than d apart along some axis
    dx = a[:, None, 0] - b[None, :, 0]
    dy = a[:, None, 1] - b[None, :, 1]
    hit = (dx * dx + dy * dy <= d * d) & (np.abs(ta[:, None] - tb[None, :]) <= dt)
    hit = np.logical_or.reduceat(np.logical_or.reduceat(hit, sa, axis=0), sb, axis=1)
    out[np.ix_(i1, i2)] = hit
    return out


def collision_reference(
    futures: Mapping[int, Mapping[str, ArrayLike]],
    d: float,
    dt: float,
    horizon_s: float,
    literal: bool = True,
) -> list[CollisionRisk]:
    """Alg. 5: uniform ``N_col / N_comb`` over path combinations.

    Args:
        futures: ``{vehicle: {path: (M, 2) predicted points}}``.
        d: spatial threshold, metres.
        dt: temporal tolerance, seconds.
        horizon_s: the horizon ``T`` the ``M`` points are spread over.
        literal: ``True``: as written, a K-D tree per second trajectory inside the pair loop
            (the baseline the benchmarks compare with). ``False``: the same summary (tested
            equal, meeting point included), with each vehicle pair's combinations decided in
            one array operation and the loops run only for the first that meets.

    Returns:
        The collision summary ``S`` as :class:`CollisionRisk`, ids sorted.
    """
    y = {
        v: {p: np.asarray(r, dtype=np.float64).reshape(-1, 2) for p, r in hyp.items()}
        for v, hyp in futures.items()
    }
    y = {v: {p: r for p, r in hyp.items() if len(r) > 0} for v, hyp in y.items()}
    vehicles = [v for v in sorted(y) if y[v]]
    summary = []
    for v1, v2 in combinations(vehicles, 2):
        a, b = y[v1], y[v2]
        n_comb = len(a) * len(b)
        if literal:
            pairs = [(p1, p2) for p1 in a for p2 in b]
        else:
            # Which combinations meet, in one array operation; the loops only for the first.
            p1s, p2s = list(a), list(b)
            hits = _combination_hits(list(a.values()), list(b.values()), horizon_s, d, dt)
            pairs = [(p1s[i], p2s[j]) for i, j in zip(*np.nonzero(hits), strict=True)]
        found = (
            (p1, p2, m)
            for p1, p2 in pairs
            if (m := _first_meeting(a[p1], b[p2], horizon_s, d, dt)) is not None
        )
        if literal:
            met = list(found)
            n_col, first = len(met), (met[0] if met else None)
        else:
            n_col, first = len(pairs), next(found, None)
        if first is not None:
            p1, p2, (t1, t2, x1, x2) = first
            at = (x1 + x2) / 2
            summary.append(
                CollisionRisk(
                    ids=(v1, v2),
                    p=n_col / n_comb,
                    n_comb=n_comb,
                    n_col=n_col,
                    paths=(p1, p2),
                    at=(float(at[0]), float(at[1])),
                    in_s=float((t1 + t2) / 2),
                )
            )
    return summary


class ReferencePipeline:
    """Algorithms 2-5 as written, chained per frame like
    :class:`vtwin.common.pipeline.SitePipeline`.

    The paper's tracker recycles IDs; here a vehicle's association history is cleared when its
    ID leaves the active set, so a recycled ID starts clean (kinder than literal, which would
    splice two vehicles' histories). Future point ``n`` lies ``n * K`` frames ahead, so the
    horizon ``T`` over which Alg. 5 spreads the ``N`` points is ``(N - 1) * K / fps``.
    Alg. 5 runs with ``literal=False`` unless asked: the same summary, without its K-D tree per
    path combination (that took about a second per frame of our town's traffic).
    """

    def __init__(
        self,
        paths: Mapping[str, ArrayLike],
        d_trk: float,
        d_path: float,
        l_samples: int,
        k_stride: int,
        n_future: int,
        d: float,
        dt: float,
        fps: float,
        literal: bool = False,
    ) -> None:
        self.tracker = ReferenceTracker(d_trk)
        self.literal = literal
        self.paths = {p: np.asarray(r, dtype=np.float64) for p, r in paths.items()}
        self.trees = build_reference_trees(self.paths)
        self.d_path, self.l_samples, self.k_stride = d_path, l_samples, k_stride
        self.n_future, self.d, self.dt = n_future, d, dt
        self.horizon_s = (n_future - 1) * k_stride / fps
        self.span = (l_samples - 1) * k_stride + 1
        self.history: dict[int, list[dict[str, int]]] = {}

    def step(self, centroids: ArrayLike) -> tuple[dict[int, FloatArray], list[CollisionRisk]]:
        """One frame: the active tracks ``{id: centroid}`` and the collision summary."""
        active = self.tracker.step(centroids)
        for v in [v for v in self.history if v not in active]:
            del self.history[v]
        futures = {}
        for v, c in active.items():
            h = self.history.setdefault(v, [])
            h.append(dict(associate_reference(self.trees, c, self.d_path)))
            del h[: -self.span]
            futures[v] = predict_reference(
                h, self.paths, self.l_samples, self.k_stride, self.n_future
            )
        return active, collision_reference(
            futures, self.d, self.dt, self.horizon_s, literal=self.literal
        )
