"""Collision probability over all vehicle pairs and path hypotheses (Alg. 5), vectorised.

For every unordered pair of vehicles and every pair of their path hypotheses, the pair of
predicted trajectories *collides* when some point of one lies within ``d`` metres of some point
of the other at times no more than ``dt`` seconds apart. The probability for the vehicle pair is
the share of hypothesis combinations that collide, each combination weighted by its two
hypotheses' weights (:class:`vtwin.common.prediction.Predictions`); with uniform weights,
the paper's ``n_col / n_comb``.

How this differs from the literal algorithm in :mod:`vtwin.common.reference` (same ``p``, ``n_comb``
and ``n_col`` on the same input; tested):

* vehicle pairs, then hypothesis pairs, whose trajectories' bounding boxes are more than ``d``
  apart are pruned before any distance is computed;
* instead of building a K-D tree over every second trajectory and querying every point of the
  first, the spatial test runs only over the point pairs that already pass the time test (a
  band around equal times, precomputed once per tick because all hypotheses share their time
  steps), for all surviving combinations at once. With ~30 points per trajectory this band is a
  few hundred distances per combination, cheaper than building a tree for each;
* the reported meeting point and ``in_s`` are those of the *earliest* colliding point pair over
  all colliding combinations (the most urgent one), not the first one the loops happen to find;
* weighted hypotheses and the same-way rule (``same_way``, ``comfortable_decel``) are ours;
  with uniform weights and ``comfortable_decel=None`` the result is the reference's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vtwin.common.prediction import Predictions

__all__ = [
    "CollisionConfig",
    "CollisionRisk",
    "Combinations",
    "assess_collisions",
    "colliding_combinations",
    "risks_of",
    "time_band",
    "time_to_collision",
    "ttc_risks",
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
        comfortable_decel: a combination where both trajectories head the same way at the
            meeting point (within 30 degrees: following, or merging behind) does not count when
            the follower could avoid it by braking at no more than this (m/s^2), the
            deceleration-rate-to-avoid-crash test of surrogate safety measures. A constant-speed
            forecast has every car that approaches a queue at a red light run into it; drivers
            brake. Used where ``same_way`` is "brake"; None counts every combination (the
            paper) whatever ``same_way`` says.
        same_way: what a same-way combination counts for: "brake" (the braking test above),
            "count" (always, as the paper) or "ignore" (never: warnings are for crossing and
            head-on conflicts; a standing vehicle counts as heading the other's way). Why
            "ignore" is the default, with the figures: docs/design.md, "Collision".
    """

    d: float = 1.5
    dt: float = 0.3
    chunk: int = 8192
    comfortable_decel: float | None = 3.0
    same_way: str = "ignore"

    def __post_init__(self) -> None:
        if not self.d > 0:
            raise ValueError(f"d must be > 0, got {self.d!r}")
        if self.dt < 0:
            raise ValueError(f"dt must be >= 0, got {self.dt!r}")
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk!r}")
        if self.same_way not in ("ignore", "brake", "count"):
            raise ValueError(
                f"same_way must be 'ignore', 'brake' or 'count', got {self.same_way!r}"
            )
        if self.comfortable_decel is not None and not self.comfortable_decel > 0:
            raise ValueError(f"comfortable_decel must be > 0, got {self.comfortable_decel!r}")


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
        kind: ``crossing``, ``merging`` or ``rear-end`` where the site's rules say (else "").
        yields: the id of the vehicle that must yield or stop, or -1.
        level: the risk the alarm rule compares with its threshold (``p`` held over the
            rule's ticks, :class:`vtwin.common.risk.AlarmRule`); None: ``p`` itself.
    """

    ids: tuple[int, int]
    p: float
    n_comb: int
    n_col: int
    paths: tuple[str, str]
    at: tuple[float, float]
    in_s: float
    kind: str = ""
    yields: int = -1
    level: float | None = None

    @property
    def alarm_level(self) -> float:
        """What the alarm threshold is compared with."""
        return self.p if self.level is None else self.level


def time_band(times: FloatArray, dt: float) -> tuple[IntArray, IntArray]:
    """Point-index pairs ``(k, l)`` with ``|times[k] - times[l]| <= dt``, earliest meeting first."""
    tk, tl = np.meshgrid(times, times, indexing="ij")
    k, l_ = np.nonzero(np.abs(tk - tl) <= dt + 1e-12)
    order = np.lexsort((np.abs(k - l_), (times[k] + times[l_])))
    return k[order].astype(np.int64), l_[order].astype(np.int64)


def _offsets(times: FloatArray, dt: float) -> list[tuple[int, Any, Any]]:
    """For each index offset ``o = l - k``, the ``(k, l)`` pairs whose times differ by <= dt
    (the same every tick of a site: made once per forecast times and ``dt``)."""
    key = (times.tobytes(), float(dt))
    band = _BANDS.get(key)
    if band is None:
        if len(_BANDS) >= 8:  # a process runs a few configurations at most
            _BANDS.clear()
        band = _BANDS[key] = _make_offsets(times, dt)
    return band


_BANDS: dict[tuple[bytes, float], list[tuple[int, Any, Any]]] = {}


def _make_offsets(times: FloatArray, dt: float) -> list[tuple[int, Any, Any]]:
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


FOLLOW_LENGTH_M = 4.5  # centre-to-centre distance at which a follower touches its leader


def _avoidable_by_braking(
    pred: Predictions, h1: IntArray, h2: IntArray, k: IntArray, l_: IntArray, decel: float | None
) -> NDArray[np.bool_]:
    """Colliding combinations that are a following conflict the follower can brake out of
    (``decel`` None: every same-way combination)."""
    n = pred.future.shape[1]

    def heading(h: IntArray, i: IntArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        a = pred.future[h, np.clip(i - 1, 0, n - 1)]
        b = pred.future[h, np.clip(i + 1, 0, n - 1)]
        d = b - a
        norm = np.hypot(d[:, 0], d[:, 1])
        # Moving or standing is a property of the whole forecast, not of the meeting index
        # (which depends on which vehicle is listed first when several point pairs tie).
        extent = pred.future[h, -1] - pred.future[h, 0]
        moving = np.hypot(extent[:, 0], extent[:, 1]) > 0.5
        return np.asarray(d / np.maximum(norm, 1e-9)[:, None]), moving & (norm > 1e-9)

    u1, moving1 = heading(h1, k)
    u2, moving2 = heading(h2, l_)
    # A standing vehicle is an obstacle ahead: the question is whether the other can stop.
    u1 = np.where(moving1[:, None], u1, u2)
    u2 = np.where(moving2[:, None], u2, u1)
    # Neither moving: nothing closes in, whatever order the pair was listed in.
    same_way = (np.einsum("ij,ij->i", u1, u2) > np.cos(np.radians(30.0))) | ~(moving1 | moving2)
    u = u1 + u2
    u /= np.maximum(np.hypot(u[:, 0], u[:, 1]), 1e-9)[:, None]
    ahead = np.einsum("ij,ij->i", pred.future[h2, 0] - pred.future[h1, 0], u)  # >0: 2 leads
    if decel is None:  # same_way="ignore": every same-way combination is left to the driver
        return np.asarray(same_way, dtype=bool)
    v1, v2 = pred.speed[h1], pred.speed[h2]
    closing = np.where(ahead > 0, v1 - v2, v2 - v1)
    gap = np.maximum(np.abs(ahead) - FOLLOW_LENGTH_M, 0.5)
    drac = np.maximum(closing, 0.0) ** 2 / (2 * gap)
    return np.asarray(same_way & (drac <= decel), dtype=bool)


def _box_gap(lo_a: FloatArray, hi_a: FloatArray, lo_b: FloatArray, hi_b: FloatArray) -> FloatArray:
    gap = np.maximum(0.0, np.maximum(lo_b - hi_a, lo_a - hi_b))
    return np.asarray(np.hypot(gap[..., 0], gap[..., 1]), dtype=np.float64)


@dataclass(frozen=True)
class Combinations:
    """The colliding hypothesis combinations of one tick, struct of arrays.

    ``veh_a``/``veh_b`` ``(P,)``: the first hypothesis row of each vehicle pair that was
    tested, ``n_comb`` ``(P,)`` its combinations; per colliding combination ``(C,)``: its
    vehicle pair (index into those), hypothesis rows ``h1``/``h2``, and the earliest meeting
    (time ``t``, point indices ``k``/``l``)."""

    veh_a: IntArray
    veh_b: IntArray
    n_comb: IntArray
    pair: IntArray
    h1: IntArray
    h2: IntArray
    t: FloatArray
    k: IntArray
    l: IntArray  # noqa: E741 (the paper's index names)

    @classmethod
    def none(cls) -> Combinations:
        z = np.zeros(0, dtype=np.int64)
        return cls(z, z, z, z, z, z, np.zeros(0), z, z)


def colliding_combinations(
    pred: Predictions, config: CollisionConfig | None = None
) -> Combinations:
    """Every hypothesis combination of every vehicle pair whose trajectories meet (Alg. 5's
    spatiotemporal test), same-way ones removed as ``config.same_way`` says."""
    cfg = config or CollisionConfig()
    h = len(pred)
    if h < 2:
        return Combinations.none()
    start, count = pred.blocks()
    n_veh = len(start)
    if n_veh < 2:
        return Combinations.none()

    lo_h = pred.future.min(axis=1)
    hi_h = pred.future.max(axis=1)
    lo_v = np.minimum.reduceat(lo_h, start, axis=0)
    hi_v = np.maximum.reduceat(hi_h, start, axis=0)

    a, b = np.triu_indices(n_veh, k=1)
    near = _box_gap(lo_v[a], hi_v[a], lo_v[b], hi_v[b]) <= cfg.d
    a, b = a[near], b[near]
    if not len(a):
        return Combinations.none()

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
    if cfg.comfortable_decel is not None and cfg.same_way != "count" and col.any():
        decel = cfg.comfortable_decel if cfg.same_way == "brake" else None
        col[col] = ~_avoidable_by_braking(pred, h1[col], h2[col], meet_k[col], meet_l[col], decel)
    return Combinations(
        start[a],
        start[b],
        n_comb,
        pair[col],
        h1[col],
        h2[col],
        meet_t[col],
        meet_k[col],
        meet_l[col],
    )


def risks_of(
    pred: Predictions, comb: Combinations, factor: FloatArray | None = None
) -> list[CollisionRisk]:
    """One :class:`CollisionRisk` per vehicle pair with a colliding combination of nonzero
    weight: ``p`` is the sum over its colliding combinations of the two hypotheses' weights
    times ``factor`` (per combination, default 1), the meeting point that of the earliest one
    that counts. Sorted by ids."""
    assert pred.weight is not None
    f = np.ones(len(comb.pair)) if factor is None else np.asarray(factor, dtype=np.float64)
    counts = f > 0
    pair, h1, h2 = comb.pair[counts], comb.h1[counts], comb.h2[counts]
    meet_t, meet_k, meet_l = comb.t[counts], comb.k[counts], comb.l[counts]
    n_pairs = len(comb.veh_a)
    n_col = np.bincount(pair, minlength=n_pairs)
    # p: the weighted share of colliding combinations (weights sum to 1 per vehicle, so the
    # combinations of a pair sum to 1); with uniform weights exactly N_col / N_comb.
    p_col = np.bincount(
        pair, weights=pred.weight[h1] * pred.weight[h2] * f[counts], minlength=n_pairs
    )
    # The earliest colliding combination of each vehicle pair reports the meeting point.
    hits = np.lexsort((meet_t, pair))
    firsts = hits[np.concatenate([[True], np.diff(pair[hits]) != 0])] if len(hits) else hits
    risks = []
    for best in firsts:
        q = pair[best]
        kk, ll = meet_k[best], meet_l[best]
        at = 0.5 * (pred.future[h1[best], kk] + pred.future[h2[best], ll])
        ida, idb = int(pred.owner[h1[best]]), int(pred.owner[h2[best]])
        pa, pb = pred.path_ids[pred.path[h1[best]]], pred.path_ids[pred.path[h2[best]]]
        if ida > idb:
            ida, idb, pa, pb = idb, ida, pb, pa
        risks.append(
            CollisionRisk(
                ids=(ida, idb),
                p=float(min(1.0, p_col[q])),
                n_comb=int(comb.n_comb[q]),
                n_col=int(n_col[q]),
                paths=(pa, pb),
                at=(float(at[0]), float(at[1])),
                in_s=float(meet_t[best]),
            )
        )
    risks.sort(key=lambda r: r.ids)
    return risks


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
    return risks_of(pred, colliding_combinations(pred, config))


# ---- the constant-velocity time-to-collision baseline -------------------------------------------


def time_to_collision(dp: FloatArray, dv: FloatArray, radius: float) -> FloatArray:
    """Seconds until two points moving at constant velocity come within ``radius`` (0 if they
    already are, inf if they never do), for relative positions ``dp`` and velocities ``dv``
    ``(M, 2)``: the smallest ``t >= 0`` with ``|dp + dv t| <= radius``."""
    dp = np.asarray(dp, dtype=np.float64).reshape(-1, 2)
    dv = np.asarray(dv, dtype=np.float64).reshape(-1, 2)
    a = np.einsum("ij,ij->i", dv, dv)
    b = 2.0 * np.einsum("ij,ij->i", dp, dv)
    c = np.einsum("ij,ij->i", dp, dp) - radius**2
    out = np.full(len(dp), np.inf)
    out[c <= 0] = 0.0
    disc = b * b - 4 * a * c
    ok = (c > 0) & (a > 1e-12) & (disc >= 0)
    t1 = (-b[ok] - np.sqrt(disc[ok])) / (2 * a[ok])
    out[np.flatnonzero(ok)[t1 >= 0]] = t1[t1 >= 0]
    return out


def ttc_risks(
    ids: IntArray, xy: FloatArray, velocity: FloatArray, radius: float, horizon_s: float
) -> list[CollisionRisk]:
    """The TTC baseline (SUMO's SSM default: warn when TTC < 3 s): every pair of tracks whose
    constant-velocity TTC is below ``horizon_s`` gets ``p = 1``, meeting where they would be."""
    n = len(ids)
    if n < 2:
        return []
    a, b = np.triu_indices(n, k=1)
    dp = xy[b] - xy[a]
    dv = velocity[b] - velocity[a]
    ttc = time_to_collision(dp, dv, radius)
    out = []
    for k in np.flatnonzero(ttc < horizon_s):
        i, j = int(a[k]), int(b[k])
        t = float(ttc[k])
        at = 0.5 * (xy[i] + velocity[i] * t + xy[j] + velocity[j] * t)
        lo, hi = sorted((int(ids[i]), int(ids[j])))
        out.append(CollisionRisk((lo, hi), 1.0, 1, 1, ("", ""), (float(at[0]), float(at[1])), t))
    return sorted(out, key=lambda r: r.ids)
