"""Collision probability over all vehicle pairs and path hypotheses (Alg. 5), vectorised.

For every unordered pair of vehicles and every pair of their path hypotheses, the pair of
predicted trajectories *collides* when some point of one lies within ``d`` metres of some point
of the other at times no more than ``dt`` seconds apart. The probability for the vehicle pair is
``n_col / n_comb``, the share of hypothesis combinations that collide (the paper's uniform
weighting).

How this differs from the literal algorithm in :mod:`common.reference` (same ``p``, ``n_comb``
and ``n_col`` on the same input; tested):

* vehicle pairs, then hypothesis pairs, whose trajectories' bounding boxes are more than ``d``
  apart are pruned before any distance is computed;
* instead of building a K-D tree over every second trajectory and querying every point of the
  first, the spatial test runs only over the point pairs that already pass the time test (a
  band around equal times, precomputed once per tick because all hypotheses share their time
  steps), for all surviving combinations at once. With ~30 points per trajectory this band is a
  few hundred distances per combination, cheaper than building a tree for each;
* the reported meeting point and ``in_s`` are those of the *earliest* colliding point pair over
  all colliding combinations (the most urgent one), not the first one the loops happen to find.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.prediction import Predictions

__all__ = [
    "CollisionConfig",
    "CollisionRisk",
    "assess_collisions",
    "risks_by_pair",
    "time_band",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class CollisionConfig:
    """Spatiotemporal test settings.

    Attributes:
        d: spatial threshold [D], metres between predicted centroids.
        dt: temporal tolerance [Delta t], seconds.
        chunk: hypothesis combinations tested per vectorised batch (bounds memory).
    """

    d: float = 2.0
    dt: float = 0.3
    chunk: int = 8192

    def __post_init__(self) -> None:
        if not self.d > 0:
            raise ValueError(f"d must be > 0, got {self.d!r}")
        if self.dt < 0:
            raise ValueError(f"dt must be >= 0, got {self.dt!r}")
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk!r}")


@dataclass(frozen=True)
class CollisionRisk:
    """The risk that two vehicles collide within the horizon.

    Attributes:
        ids: the two track ids, smaller first.
        p: collision probability in [0, 1].
        n_comb: hypothesis combinations evaluated.
        n_col: combinations that collide.
        paths: path id of each vehicle in the earliest colliding combination.
        at: predicted meeting point, metres.
        in_s: seconds from now until that meeting.
    """

    ids: tuple[int, int]
    p: float
    n_comb: int
    n_col: int
    paths: tuple[str, str]
    at: tuple[float, float]
    in_s: float


def time_band(times: FloatArray, dt: float) -> tuple[IntArray, IntArray]:
    """Point-index pairs ``(k, l)`` with ``|times[k] - times[l]| <= dt``, earliest meeting first."""
    tk, tl = np.meshgrid(times, times, indexing="ij")
    k, l_ = np.nonzero(np.abs(tk - tl) <= dt + 1e-12)
    order = np.lexsort((np.abs(k - l_), (times[k] + times[l_])))
    return k[order].astype(np.int64), l_[order].astype(np.int64)


def _offsets(times: FloatArray, dt: float) -> list[tuple[int, Any, Any]]:
    """For each index offset ``o = l - k``, the ``(k, l)`` pairs whose times differ by <= dt."""
    n = len(times)
    out: list[tuple[int, Any, Any]] = []
    for o in range(-(n - 1), n):
        k = np.arange(max(0, -o), min(n, n - o))
        ok = np.abs(times[k] - times[k + o]) <= dt + 1e-12
        if ok.all():
            sl = slice(int(k[0]), int(k[-1]) + 1)
            out.append((o, sl, slice(sl.start + o, sl.stop + o)))
        elif ok.any():
            out.append((o, k[ok], k[ok] + o))
    return out


def _first_meeting(
    f1: FloatArray,
    f2: FloatArray,
    times: FloatArray,
    band: list[tuple[int, Any, Any]],
    d2: float,
) -> tuple[FloatArray, IntArray, IntArray]:
    """Earliest ``(k, l)`` in the band with ``|f1[:, k] - f2[:, l]|^2 <= d2``, per row.

    Returns:
        meeting time ``(t_k + t_l) / 2`` (inf where none), k and l (-1 where none), each ``(C,)``.
    """
    c = len(f1)
    best_t = np.full(c, np.inf)
    best_k = np.full(c, -1, dtype=np.int64)
    best_l = np.full(c, -1, dtype=np.int64)
    ar = np.arange(len(times))
    # x and y as separate contiguous (C, N) arrays: about twice as fast as reducing over xy.
    x1, y1 = np.ascontiguousarray(f1[..., 0]), np.ascontiguousarray(f1[..., 1])
    x2, y2 = np.ascontiguousarray(f2[..., 0]), np.ascontiguousarray(f2[..., 1])
    for _, k, l_ in band:
        dx = x1[:, k] - x2[:, l_]
        dy = y1[:, k] - y2[:, l_]
        hit = dx * dx + dy * dy <= d2
        anyhit = hit.any(axis=1)
        if not anyhit.any():
            continue
        j = hit.argmax(axis=1)  # times increase, so the first hit of an offset is its earliest
        kj, lj = ar[k][j], ar[l_][j]
        t = 0.5 * (times[kj] + times[lj])
        better = anyhit & (t < best_t)
        best_t[better], best_k[better], best_l[better] = t[better], kj[better], lj[better]
    return best_t, best_k, best_l


def _box_gap(lo_a: FloatArray, hi_a: FloatArray, lo_b: FloatArray, hi_b: FloatArray) -> FloatArray:
    gap = np.maximum(0.0, np.maximum(lo_b - hi_a, lo_a - hi_b))
    return np.asarray(np.hypot(gap[..., 0], gap[..., 1]), dtype=np.float64)


def assess_collisions(
    pred: Predictions, config: CollisionConfig | None = None
) -> list[CollisionRisk]:
    """Alg. 5 over every vehicle pair with at least one colliding hypothesis combination.

    Args:
        pred: hypotheses of all vehicles at one tick.
        config: thresholds.

    Returns:
        One :class:`CollisionRisk` per vehicle pair with ``p > 0``, sorted by ids.
    """
    cfg = config or CollisionConfig()
    h = len(pred)
    if h < 2:
        return []
    owner = pred.owner
    change = np.flatnonzero(np.diff(owner) != 0) + 1
    start = np.concatenate([[0], change]).astype(np.int64)
    count = np.diff(np.concatenate([start, [h]])).astype(np.int64)
    n_veh = len(start)
    if n_veh < 2:
        return []

    lo_h = pred.future.min(axis=1)
    hi_h = pred.future.max(axis=1)
    lo_v = np.minimum.reduceat(lo_h, start, axis=0)
    hi_v = np.maximum.reduceat(hi_h, start, axis=0)

    a, b = np.triu_indices(n_veh, k=1)
    near = _box_gap(lo_v[a], hi_v[a], lo_v[b], hi_v[b]) <= cfg.d
    a, b = a[near], b[near]
    if not len(a):
        return []

    # Every hypothesis combination of every surviving vehicle pair.
    n_comb = count[a] * count[b]
    pair = np.repeat(np.arange(len(a)), n_comb)
    offset = np.concatenate([[0], np.cumsum(n_comb)[:-1]])
    local = np.arange(int(n_comb.sum())) - offset[pair]
    h1 = start[a][pair] + local // count[b][pair]
    h2 = start[b][pair] + local % count[b][pair]
    close = _box_gap(lo_h[h1], hi_h[h1], lo_h[h2], hi_h[h2]) <= cfg.d
    pair, h1, h2 = pair[close], h1[close], h2[close]

    times = pred.times
    band = _offsets(times, cfg.dt)
    # Necessary condition, cheap: if x1[k] meets x2[l] with |k - l| <= w, then at the same time
    # step |x1[k] - x2[k]| <= d + reach2, reach2 being how far vehicle 2 moves in w steps.
    w = max((abs(o) for o, _, _ in band), default=0)
    steps = np.hypot(*np.diff(pred.future, axis=1).transpose(2, 0, 1))
    reach = w * (steps.max(axis=1) if steps.shape[1] else np.zeros(h))
    radius = cfg.d + np.minimum(reach[h1], reach[h2])
    meet_t = np.full(len(pair), np.inf)
    meet_k = np.full(len(pair), -1, dtype=np.int64)
    meet_l = np.full(len(pair), -1, dtype=np.int64)
    d2 = cfg.d**2
    for lo in range(0, len(pair), cfg.chunk):
        sl = slice(lo, lo + cfg.chunk)
        f1, f2 = pred.future[h1[sl]], pred.future[h2[sl]]
        diff = f1 - f2
        near = np.einsum("cnj,cnj->cn", diff, diff).min(axis=1) <= radius[sl] ** 2
        rows = np.flatnonzero(near)
        if not len(rows):
            continue
        mt, mk, ml = _first_meeting(f1[rows], f2[rows], times, band, d2)
        idx = rows + lo
        meet_t[idx], meet_k[idx], meet_l[idx] = mt, mk, ml

    col = meet_k >= 0
    n_col = np.bincount(pair[col], minlength=len(a))

    # The earliest colliding combination of each vehicle pair reports the meeting point.
    hits = np.flatnonzero(col)
    hits = hits[np.lexsort((meet_t[hits], pair[hits]))]
    firsts = hits[np.concatenate([[True], np.diff(pair[hits]) != 0])] if len(hits) else hits
    risks = []
    for best in firsts:
        q = pair[best]
        kk, ll = meet_k[best], meet_l[best]
        at = 0.5 * (pred.future[h1[best], kk] + pred.future[h2[best], ll])
        ida, idb = int(owner[h1[best]]), int(owner[h2[best]])
        pa, pb = pred.path_ids[pred.path[h1[best]]], pred.path_ids[pred.path[h2[best]]]
        if ida > idb:
            ida, idb, pa, pb = idb, ida, pb, pa
        risks.append(
            CollisionRisk(
                ids=(ida, idb),
                p=float(n_col[q] / n_comb[q]),
                n_comb=int(n_comb[q]),
                n_col=int(n_col[q]),
                paths=(pa, pb),
                at=(float(at[0]), float(at[1])),
                in_s=float(meet_t[best]),
            )
        )
    risks.sort(key=lambda r: r.ids)
    return risks


def risks_by_pair(risks: Sequence[CollisionRisk]) -> dict[tuple[int, int], CollisionRisk]:
    """Index risks by their id pair."""
    return {r.ids: r for r in risks}
