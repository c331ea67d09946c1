"""Collision risk that knows the rules of the road: expectation against intention.

The forecast (:mod:`vtwin.common.prediction`) says where each vehicle goes if it keeps doing
what it does (its *intention*, one trajectory per path hypothesis). The site's rules
(:mod:`vtwin.common.rules`) and the signal states say what it is *expected* to do: a vehicle
that must stop (red, yellow) or yield (a permissive green against a protected one, a minor
link) is expected to brake to its stop line, or before the conflict point when it is past the
line, and wait. After Lefevre, Laugier and Ibanez-Guzman (IEEE IV 2012), the risk of a
conflict is the chance that such a vehicle will *not* comply, times the chance the two meet if
it goes on:

* each colliding combination of path hypotheses (Alg. 5's spatiotemporal test) counts with its
  two hypotheses' weights times ``P(goes)`` of the vehicle that must yield there (1 where
  neither must, or where the site has no rules: the previous method);
* ``P(goes)`` (:func:`p_goes`) is small (``floor``) while the vehicle can still stop at a
  comfortable rate or is already braking hard enough, and grows to 1 as the deceleration it
  would need exceeds what it shows by more than ``comply_decel`` up to ``hard_decel``; once past
  its stopping point it has gone.

Same-way conflicts (following) are not judged by the forecast but by the rear-end rule
(:func:`rear_end_risks`): a follower closing on a leader that is stopped or braking, when the
follower could no longer stop behind the leader's stopping point without braking harder than it
does by ``comply_decel`` .. ``hard_decel`` (DRAC against what the follower shows), times the
leader's weight on going the follower's way (:func:`same_way_weights`).

Two tracks that may be one vehicle seen twice (:class:`TwinPairs`: the younger confirmed next
to the other, and never apart since) raise no risk against each other.

The alarm decision (:class:`AlarmRule`) is one explicit rule: a pair's ``p`` held at or above
the threshold for ``hold`` consecutive ticks.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vtwin.common.collision import (
    FOLLOW_LENGTH_M,
    CollisionConfig,
    CollisionRisk,
    Combinations,
    colliding_combinations,
    risks_of,
)
from vtwin.common.paths import PathMap
from vtwin.common.prediction import Predictions
from vtwin.common.rules import PathConflict, SiteRules

__all__ = [
    "AlarmRule",
    "RiskConfig",
    "RiskModel",
    "TwinPairs",
    "p_goes",
    "rear_end_risks",
    "same_way_weights",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
MIN_GAP_M = 0.5  # bumper to bumper, below which a same-path pair is not a follower and leader
SAME_WAY_COS = 0.5  # two driving directions within 60 degrees go the same way
# A conflict seen from one path, and whether that path and the other must stop or yield now.
YieldAt = tuple[PathConflict, bool, bool]


@dataclass(frozen=True)
class RiskConfig:
    """Expectation settings (m/s^2, m, s).

    Attributes:
        floor: ``P(goes)`` of a vehicle that shows every sign of complying (a driver may still
            fail: never 0).
        comply_decel: deceleration a complying driver may still need beyond what it shows.
        hard_decel: missing deceleration at which the vehicle is taken to go on (P = 1).
        clear_m: a vehicle past its stop line is expected to wait this far (centre) before
            the conflict point.
        rear_gap_s: the rear-end rule looks at leaders at most this many seconds ahead of the
            follower at its speed.
        rear_comply, rear_hard: the rear-end rule's ramp, deceleration the follower needs
            beyond what it shows (a follower may brake later and harder than a driver who
            must yield: closing on a queue is ordinary driving).
        braking: a leader decelerating at least this much counts as braking.
        stopped_v: speed under which a vehicle counts as standing, m/s.
        unknown_decel: the deceleration a vehicle whose track is too young to show one is
            taken to have (it may be braking already: no evidence is not evidence of going
            on; measured on the tuning suite, fresh tracks were a large share of the false
            alarms without it).
        ppet_s: where one of two vehicles must yield at a conflict of the rules, their
            combination also counts when each one's arrival at the conflict point (at its
            current speed, see ``ppet_hold``) is within ``ppet_horizon_s`` and the two arrivals
            are at most ``ppet_s`` apart (a predicted post-encroachment time, as Traffic
            Intelligence's pPET), even where the two forecasts do not meet within ``d`` and
            ``dt``: a driver who must stop and will not is a danger before the forecasts
            agree to the tenth of a second. None: the forecasts alone.
        ppet_hold: in the pPET test, each vehicle arrives at its current speed, its fitted
            acceleration left out. A yielder's braking already counts through ``P(goes)``;
            the other vehicle's braking is its answer to the danger, not a sign that there
            is none; and an acceleration fitted over the last second, held for seconds, is
            the larger error. Found from the tuning suite's collisions:
            1.5 s before contact, 19 of 41 crossing and merging pairs had their true paths
            judged apart, 10 of them because one of the two, braking, was forecast to stop
            short of the conflict point, 7 because the two arrivals at their fitted
            accelerations were 0.54-1.22 s apart (at constant speed, the 25 measured 2 s
            before contact arrived within 0.52 s of each other). False: both at their
            fitted acceleration.
        merge_follow: at a merge of two paths into one lane where one vehicle must yield,
            whichever reaches the merge point second follows the other into the lane. If
            the yielder is second, complying is fitting in behind (reaching the point a car
            length after the other) or stopping, whichever asks less deceleration, and its
            ``P(goes)`` ramps on that. If it is first, its ``P(goes)`` (stopping) is
            multiplied by the ramp, ``comply_decel`` to ``hard_decel``, of the deceleration
            the other would need to stay behind it (closing speed squared over twice the
            gap when the yielder reaches the point, less what it shows): a merge into a gap
            the other driver closes by braking gently is ordinary driving, one that forces
            it to brake hard is the danger. False (the default): a merge counts like a
            crossing. Measured in docs/risk.md: fewer false alarms, fewer and later warnings.
        unruled: factor for a combination of two paths that both have rules but do not
            conflict by them (their forecasts met all the same: paths of two zones that
            overlap on the road between them, an opposite lane, a forecast extrapolated past
            a path's end); 1 counts it as the forecast says. Paths without rules always
            count as the forecast says.
        twin_m: two tracks, the younger confirmed less than this far (centre to centre) from
            the other and never this far apart since, may be one vehicle seen twice
            (:class:`TwinPairs`): no risk between them. Measured on the tuning suite's video
            (docs/risk.md, "Twins born beside their vehicle"): the twins warned against their
            own vehicle were confirmed 3.5-7.7 m from it and stayed within 8.1 m, the real
            pairs warned were confirmed at least 12.4 m apart. The twin's cars queue 6.5 m
            apart centre to centre (a 4.5 m car and a 2 m gap; a van 7.6 m), but standing
            vehicles raise no risk, and moving off they part beyond this. 0 turns it off.
        twin_release_m: such a pair counts as two vehicles once this far apart (at least
            ``twin_m``): a twin born behind a vehicle that stops lags behind it and then closes
            in again. On the seed 51 check suite and the seed 11 held-out video, twins
            confirmed within 8.5 m of their vehicle reached 8.6-9.3 m before closing in and
            being warned against it (docs/risk.md); real pairs born within ``twin_m`` are
            vehicles in a queue, which seldom part and close in again.
    """

    floor: float = 0.02
    comply_decel: float = 2.0
    hard_decel: float = 5.0
    clear_m: float = 4.0
    rear_gap_s: float = 4.0
    rear_comply: float = 4.5
    rear_hard: float = 8.0
    braking: float = 1.5
    stopped_v: float = 0.5
    unknown_decel: float = 3.0
    ppet_s: float | None = 0.5
    ppet_horizon_s: float = 4.0
    ppet_hold: bool = True
    merge_follow: bool = False
    unruled: float = 0.0
    twin_m: float = 8.5
    twin_release_m: float = 12.0

    def __post_init__(self) -> None:
        if not 0 < self.floor <= 1:
            raise ValueError(f"floor must be in (0, 1], got {self.floor!r}")
        if not 0 <= self.comply_decel < self.hard_decel:
            raise ValueError(
                f"need 0 <= comply_decel < hard_decel, got {self.comply_decel!r}, "
                f"{self.hard_decel!r}"
            )
        if not 0 <= self.rear_comply < self.rear_hard:
            raise ValueError(
                f"need 0 <= rear_comply < rear_hard, got {self.rear_comply!r}, {self.rear_hard!r}"
            )
        if not 0 <= self.unruled <= 1:
            raise ValueError(f"unruled must be in [0, 1], got {self.unruled!r}")
        _check_twin_distances(self.twin_m, self.twin_release_m, ("twin_m", "twin_release_m"))


def _check_twin_distances(radius: float, release: float, names: tuple[str, str]) -> None:
    """A twin pair's birth radius and release distance (named ``names`` in the error): finite,
    the radius >= 0, the release at least the radius."""
    r, q = names
    if not 0 <= radius < np.inf:
        raise ValueError(f"{r} must be finite and >= 0, got {radius!r}")
    if not radius <= release < np.inf:
        raise ValueError(f"{q} must be finite and >= {r} ({radius!r}), got {release!r}")


def _ramp(missing: Any, lo: float, hi: float) -> Any:
    """0 up to ``lo``, 1 from ``hi``, linear between (the missing deceleration's ramp)."""
    return np.clip((missing - lo) / (hi - lo), 0, 1)


def _shown(a: ArrayLike, cfg: RiskConfig) -> FloatArray:
    """The deceleration vehicles with fitted accelerations ``a`` show (m/s^2, >= 0); an
    unknown ``a`` (NaN: a track too young) counts as ``unknown_decel``."""
    a = np.asarray(a, dtype=np.float64)
    return np.asarray(
        np.where(np.isnan(a), cfg.unknown_decel, np.maximum(-np.nan_to_num(a), 0.0)),
        dtype=np.float64,
    )


def p_goes(
    s: FloatArray, v: FloatArray, a: FloatArray, stop_s: FloatArray, cfg: RiskConfig
) -> FloatArray:
    """Chance that vehicles at arc lengths ``s`` with speed ``v`` and acceleration ``a`` along
    their paths do not stop at ``stop_s`` (all ``(H,)``): ``floor`` while the deceleration they
    would need, less the deceleration they show, is at most ``comply_decel``; rising linearly
    to 1 at ``hard_decel``; 1 once past ``stop_s`` and moving; ``floor`` while standing. An
    unknown ``a`` (NaN) counts as braking at ``unknown_decel``."""
    s, v, a, stop_s = (np.asarray(x, dtype=np.float64) for x in (s, v, a, stop_s))
    d = stop_s - s
    need = v**2 / (2.0 * np.maximum(d, 0.25))
    missing = need - _shown(a, cfg)
    ramp = _ramp(missing, cfg.comply_decel, cfg.hard_decel)
    g = cfg.floor + (1.0 - cfg.floor) * ramp
    g = np.where(d <= 0, 1.0, g)
    return np.asarray(np.where(v < cfg.stopped_v, cfg.floor, g), dtype=np.float64)


def _stop_target(
    rules: SiteRules, path: str, node: str, s: float, s_conflict: float, clear: float
) -> float:
    """Where a vehicle on ``path`` at ``s`` is expected to stop for a conflict at
    ``s_conflict``: its stop line while before it, else short of the conflict point."""
    ln = rules.link(path, node)
    wait = s_conflict - clear
    if ln is not None and s < ln.stop_s and ln.stop_s <= wait + clear:
        return ln.stop_s
    return wait


def _arrival(dist: FloatArray, v: FloatArray, a: FloatArray) -> FloatArray:
    """Seconds to cover ``dist`` metres from speed ``v`` at constant acceleration ``a``
    (unknown: 0); 0 for a vehicle on the point now (within 2 m past it), inf for one further
    past it or that stops short of it."""
    a = np.nan_to_num(a)
    dist = np.asarray(dist, dtype=np.float64)
    out = np.full(len(dist), np.inf)
    on = (dist <= 0) & (dist > -2.0)
    out[on] = 0.0
    ahead = dist > 0
    vv = np.maximum(v, 0.0)
    disc = vv**2 + 2.0 * a * dist
    moving = ahead & (disc >= 0)
    flat = moving & (np.abs(a) < 1e-6)
    out[flat & (vv > 0.1)] = dist[flat & (vv > 0.1)] / vv[flat & (vv > 0.1)]
    curved = moving & ~flat
    t = (-vv[curved] + np.sqrt(disc[curved])) / a[curved]
    out[curved] = np.where(t >= 0, t, np.inf)
    return out


def _union(
    pred: Predictions, comb: Combinations, h1: IntArray, h2: IntArray, t: FloatArray
) -> Combinations:
    """``comb`` with the combinations ``h1``/``h2`` (meeting at ``t`` s) added, vehicle pairs
    renumbered."""
    start, count = pred.blocks()
    veh_of = np.repeat(np.arange(len(start)), count)
    all_h1 = np.concatenate([comb.h1, h1])
    all_h2 = np.concatenate([comb.h2, h2])
    va, vb = veh_of[all_h1], veh_of[all_h2]
    keys = va * len(start) + vb
    uniq, pair = np.unique(keys, return_inverse=True)
    ua, ub = uniq // len(start), uniq % len(start)
    n = len(pred.times)
    k = np.clip(np.searchsorted(pred.times, t), 0, n - 1).astype(np.int64)
    return Combinations(
        start[ua],
        start[ub],
        count[ua] * count[ub],
        pair.astype(np.int64),
        all_h1.astype(np.int64),
        all_h2.astype(np.int64),
        np.concatenate([comb.t, t]),
        np.concatenate([comb.k, k]),
        np.concatenate([comb.l, k]),
    )


def same_way_weights(pred: Predictions, path_map: PathMap) -> FloatArray:
    """Per hypothesis ``(H,)``: its vehicle's weight on the hypotheses (its own included)
    whose paths, where the vehicle is on them, drive within 60 degrees of this one's way.
    A vehicle on the paths of one lane, whichever way it turns later, has 1 on each; one
    whose point lies between two opposite lanes has on each lane's paths the weight its
    route posterior gives that lane. A path the map does not know counts as going every
    way."""
    assert pred.weight is not None
    h = len(pred)
    known = np.array([path_map.index_of.get(p, -1) for p in pred.path_ids], dtype=np.int64)
    k = known[pred.path] if h else np.zeros(0, dtype=np.int64)
    ahead = path_map.positions(np.maximum(k, 0), np.stack([pred.s, pred.s + 1.0], axis=1))
    way = ahead[:, 1] - ahead[:, 0]
    way /= np.maximum(np.hypot(way[:, 0], way[:, 1]), 1e-9)[:, None]
    out = np.ones(h)
    for rows in pred.by_track().values():
        r = np.asarray(rows)
        same = (way[r] @ way[r].T >= SAME_WAY_COS) | (k[r] < 0)[:, None] | (k[r] < 0)[None, :]
        out[r] = same.astype(np.float64) @ pred.weight[r]
    return out


def rear_end_risks(
    pred: Predictions, cfg: RiskConfig, d: float, path_map: PathMap | None = None
) -> list[CollisionRisk]:
    """The rear-end rule on hypotheses that share a path: for each pair of vehicles on one
    path, the follower behind the leader (arc length), the leader standing or braking, the
    gap under ``rear_gap_s`` at the follower's speed; ``p`` is the follower's hypothesis weight
    times the ramp of (deceleration the follower needs to stop behind the leader's stopping
    point, less what it shows) from ``rear_comply`` to ``rear_hard``, summed over the paths
    they share, times the leader's weight on going the follower's way
    (:func:`same_way_weights` along ``path_map``, worked out only on a tick with such a pair;
    None: 1, as if every vehicle went the way of every path it is on). ``d``: the collision
    distance (centre to centre beyond a car length)."""
    assert pred.weight is not None and pred.accel is not None
    s, v, a, w = pred.s, pred.speed, pred.accel, pred.weight
    ok = np.isfinite(s)
    out: dict[tuple[int, int], list[Any]] = {}
    for p in np.unique(pred.path[ok]):
        rows = np.flatnonzero(ok & (pred.path == p))
        if len(rows) < 2:
            continue
        rows = rows[np.argsort(s[rows])]
        for i, j in zip(rows[:-1], rows[1:], strict=True):  # follower i, its leader j
            if pred.owner[i] == pred.owner[j]:
                continue
            gap = s[j] - s[i] - FOLLOW_LENGTH_M
            vf, vl = v[i], v[j]
            # Closer than touching is not a follower (two tracks on one vehicle, or a crash
            # already under way: too late to warn either way).
            if gap < MIN_GAP_M or vf < cfg.stopped_v or gap > cfg.rear_gap_s * vf or vf <= vl:
                continue
            leader_brakes = bool(a[j] <= -cfg.braking)  # unknown (NaN): not braking
            if not (vl < cfg.stopped_v or leader_brakes):
                continue
            leader_stop = 0.0 if vl < cfg.stopped_v else vl**2 / (2.0 * -a[j])
            room = max(gap + leader_stop - max(d - FOLLOW_LENGTH_M, 0.0), 0.25)
            need = vf**2 / (2.0 * room)
            missing = need - float(_shown(a[i], cfg))
            ramp = float(_ramp(missing, cfg.rear_comply, cfg.rear_hard))
            if ramp <= 0:
                continue
            ids = (int(pred.owner[i]), int(pred.owner[j]))
            key = (min(ids), max(ids))
            in_s = max(gap, 0.0) / max(vf - vl, 1e-6)
            at = pred.future[j, 0] if len(pred.times) else np.zeros(2)
            pid = pred.path_ids[int(p)]
            row = out.setdefault(key, [0.0, ids[0], in_s, float(at[0]), float(at[1]), 0.0, pid, []])
            # The follower's weight on this path: both are in this lane now, whichever way the
            # leader goes on (w_i w_j would make two cars of one queue a third as likely).
            row[0] += float(w[i] * ramp)
            row[5] += 1
            row[7].append(int(j))  # the leader's hypotheses in the pair
            if in_s < row[2]:
                row[2:5] = [in_s, float(at[0]), float(at[1])]
                row[6] = pid
    risks = []
    way = same_way_weights(pred, path_map) if out and path_map is not None else None
    # paths: the shared path of the most urgent pair of hypotheses, for both vehicles.
    for key, (pr, follower, in_s, x, y, n, pid, leads) in out.items():
        lead_way = 1.0 if way is None else float(way[leads].max())
        risks.append(
            CollisionRisk(
                ids=key,
                p=float(min(pr, 1.0) * lead_way),
                n_comb=int(n),
                n_col=int(n),
                paths=(pid, pid),
                at=(x, y),
                in_s=float(in_s),
                kind="rear-end",
                yields=int(follower),
            )
        )
    return sorted(risks, key=lambda r: r.ids)


@dataclass
class AlarmRule:
    """A pair is an alarm while its ``p`` has been at or above ``p`` for ``hold`` consecutive
    ticks: the level :meth:`update` gives is the lowest ``p`` of the pair's last ``hold``
    ticks (what a threshold sweep compares, so every threshold applies the same
    persistence)."""

    p: float = 0.5
    hold: int = 1
    _recent: dict[tuple[int, int], list[float]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.hold < 1:
            raise ValueError(f"hold must be >= 1, got {self.hold!r}")

    def update(self, risks: list[CollisionRisk]) -> dict[tuple[int, int], float]:
        """One tick's risks -> each pair's held level (pairs absent this tick are reset)."""
        now: dict[tuple[int, int], list[float]] = {}
        for r in risks:
            hist = (self._recent.get(r.ids, []) + [r.p])[-self.hold :]
            now[r.ids] = hist
        self._recent = now
        return {ids: (min(h) if len(h) >= self.hold else 0.0) for ids, h in now.items()}


@dataclass
class TwinPairs:
    """Pairs of tracks that may be one vehicle seen twice: the younger was confirmed less
    than ``radius_m`` from the other, and the two have not been ``release_m`` or more apart
    since. A vehicle the fusion leaves as two points (two cameras' errors beyond its gate)
    gets a second track born beside its own, which then follows it a few metres ahead or
    behind; two vehicles come into view apart. Tracks present at the first update are not
    taken to be born then (a service starting on a busy site). ``release_m`` None: the
    ``radius_m``."""

    radius_m: float = 8.5
    release_m: float | None = None
    _known: set[int] | None = field(default=None, repr=False)
    _pairs: set[tuple[int, int]] = field(default_factory=set, repr=False)

    def __post_init__(self) -> None:
        _check_twin_distances(self.radius_m, self.release, ("radius_m", "release_m"))

    @property
    def release(self) -> float:
        """Distance at which a pair counts as two vehicles, m."""
        return self.radius_m if self.release_m is None else self.release_m

    def update(self, positions: Mapping[int, tuple[float, float]]) -> set[tuple[int, int]]:
        """This tick's tracks (id -> position, m) -> the pairs (smaller id first) that may
        be one vehicle."""
        ids = list(positions)
        xy = np.array([positions[i] for i in ids], dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(xy).all():
            raise ValueError("track positions must be finite")
        index = {int(i): k for k, i in enumerate(ids)}
        pairs = set()
        for a, b in self._pairs:
            ka, kb = index.get(a), index.get(b)
            if ka is not None and kb is not None and _dist(xy[ka], xy[kb]) < self.release:
                pairs.add((a, b))
        if self._known is not None and self.radius_m > 0:
            new = [k for k, i in enumerate(ids) if int(i) not in self._known]
            if new:
                d = np.linalg.norm(xy[new][:, None, :] - xy[None, :, :], axis=2)
                for r, c in zip(*np.nonzero(d < self.radius_m), strict=True):
                    a, b = int(ids[new[int(r)]]), int(ids[int(c)])
                    if a != b:
                        pairs.add((min(a, b), max(a, b)))
        self._known = set(index)
        self._pairs = pairs
        return set(pairs)


def _dist(a: FloatArray, b: FloatArray) -> float:
    return float(np.hypot(*(a - b)))


class RiskModel:
    """Rules-aware collision risk for one site, tick by tick (the collision service's)."""

    def __init__(
        self,
        collision: CollisionConfig,
        rules: SiteRules | None = None,
        config: RiskConfig | None = None,
        alarm: AlarmRule | None = None,
        path_map: PathMap | None = None,
    ) -> None:
        """``path_map``: the site's paths, which tell the rear-end rule which way each
        hypothesis drives (:func:`same_way_weights`); None: every vehicle goes the way of every
        path it is on."""
        self.collision = collision
        self.path_map = path_map
        self.rules = rules or SiteRules()
        self.config = config or RiskConfig()
        self.alarm = alarm or AlarmRule()
        self.signals: dict[str, str] = {}
        self.twins = TwinPairs(self.config.twin_m, self.config.twin_release_m)

    def set_signal(self, tls: str, state: str) -> None:
        """The latest state string of traffic light ``tls``."""
        self.signals[tls] = state

    def _yield_table(self, pred: Predictions) -> dict[tuple[int, int], YieldAt]:
        """Per ordered pair of the tick's path indices that conflict by the rules: the
        conflict seen from the first, and whether each must stop or yield now (signals as
        last set). Computed once a tick, from the rules' own conflicts."""
        index = {p: k for k, p in enumerate(pred.path_ids)}
        table: dict[tuple[int, int], YieldAt] = {}
        for c in self.rules.conflicts:
            ia, ib = index.get(c.a), index.get(c.b)
            if ia is None or ib is None:
                continue
            ya, yb = self.rules.must_yield(c, self.signals)
            table[(ia, ib)] = (c, ya, yb)
            table[(ib, ia)] = (c.swapped(), yb, ya)
        return table

    def _factors(
        self, pred: Predictions, comb: Combinations, table: dict[tuple[int, int], YieldAt]
    ) -> tuple[FloatArray, list[tuple[str, int]]]:
        """Per colliding combination: the factor ``P(goes)`` of whoever must yield, and
        (kind, row of the yielder or -1)."""
        cfg, rules = self.config, self.rules
        assert pred.accel is not None
        f = np.ones(len(comb.h1))
        info: list[tuple[str, int]] = []
        goes: dict[tuple[int, int], float] = {}  # (row, the other's path): P(goes)
        for c, (i, j) in enumerate(zip(comb.h1.tolist(), comb.h2.tolist(), strict=True)):
            ia, ib = int(pred.path[i]), int(pred.path[j])
            entry = table.get((ia, ib))
            if entry is None:
                pa, pb = pred.path_ids[ia], pred.path_ids[ib]
                known = pa in rules.links and pb in rules.links
                f[c] = cfg.unruled if known else 1.0
                info.append(("crossing", -1))
                continue
            conflict, ya, yb = entry
            if cfg.merge_follow and conflict.kind == "merging" and ya != yb:
                y, q = (i, j) if ya else (j, i)
                f[c] = self._merge(pred, y, q, conflict, ya)
                info.append((conflict.kind, y))
                continue
            yielder = -1
            for yes, row, other, path, s_c in (
                (ya, i, ib, conflict.a, conflict.s_a),
                (yb, j, ia, conflict.b, conflict.s_b),
            ):
                if not yes or not np.isfinite(pred.s[row]):
                    continue
                key = (row, other)
                if key not in goes:
                    goes[key] = self._goes(pred, row, path, conflict.node, s_c)[1]
                f[c] *= goes[key]
                yielder = row
            info.append((conflict.kind, yielder))
        return f, info

    def _goes(
        self, pred: Predictions, row: int, path: str, node: str, s_conflict: float
    ) -> tuple[float, float]:
        """Where hypothesis ``row`` on ``path`` is expected to stop for a conflict at
        ``s_conflict`` of junction ``node``, and its ``P(goes)`` against that."""
        assert pred.accel is not None
        stop = _stop_target(
            self.rules, path, node, float(pred.s[row]), s_conflict, self.config.clear_m
        )
        r = slice(row, row + 1)
        goes = p_goes(pred.s[r], pred.speed[r], pred.accel[r], np.array([stop]), self.config)
        return stop, float(goes[0])

    def _merge(
        self, pred: Predictions, y: int, q: int, conflict: PathConflict, a_yields: bool
    ) -> float:
        """``merge_follow``'s factor for the yielder ``y`` and the other vehicle ``q``."""
        cfg, rules = self.config, self.rules
        assert pred.accel is not None
        if not (np.isfinite(pred.s[y]) and np.isfinite(pred.s[q])):
            return 1.0
        s_y, s_q = (conflict.s_a, conflict.s_b) if a_yields else (conflict.s_b, conflict.s_a)
        path = conflict.a if a_yields else conflict.b
        stop, goes = self._goes(pred, y, path, conflict.node, s_y)
        if rules.must_stop(path, conflict.node, self.signals):
            return goes  # a red or yellow light: stopping is what complying is
        d = np.array([s_y - pred.s[y], s_q - pred.s[q]])
        v = np.array([pred.speed[y], pred.speed[q]])
        a = np.array([pred.accel[y], pred.accel[q]])
        t_y, t_q = _arrival(d, v, a)
        if np.isfinite(t_y) and t_y < t_q:
            # The yielder first: its P(goes), times how hard the other must brake behind it.
            v_y = max(float(v[0] + np.nan_to_num(a[0]) * t_y), 0.0)
            gap = float(d[1] - v[1] * t_y) - FOLLOW_LENGTH_M
            if gap <= MIN_GAP_M:
                return goes
            need = max(float(v[1]) - v_y, 0.0) ** 2 / (2.0 * gap)
            shown = float(_shown(a[1], cfg))
            return goes * float(_ramp(need - shown, cfg.comply_decel, cfg.hard_decel))
        if not np.isfinite(t_q) or d[0] <= 0 or v[0] < cfg.stopped_v:
            return goes
        # The other first: the yielder complies by reaching the point a car length after it,
        # or by stopping, whichever is gentler.
        t_req = float(t_q) + FOLLOW_LENGTH_M / max(float(v[1]), cfg.stopped_v)
        fit = max(-2.0 * (float(d[0]) - float(v[0]) * t_req) / t_req**2, 0.0)
        halt = float(v[0]) ** 2 / (2.0 * max(stop - float(pred.s[y]), 0.25))
        shown = float(_shown(a[0], cfg))
        ramp = float(_ramp(min(fit, halt) - shown, cfg.comply_decel, cfg.hard_decel))
        return cfg.floor + (1.0 - cfg.floor) * ramp

    def _ppet_combinations(
        self, pred: Predictions, comb: Combinations, table: dict[tuple[int, int], YieldAt]
    ) -> Combinations:
        """``comb`` plus the hypothesis combinations whose predicted post-encroachment time at
        a conflict of the rules, where one of them must yield, is at most ``ppet_s``
        (arrivals at constant speed with ``ppet_hold``)."""
        cfg = self.config
        h = len(pred)
        if cfg.ppet_s is None or h < 2:
            return comb
        p_n = len(pred.path_ids)
        s_at = np.full((p_n, p_n), np.nan)
        for (i, j), (c, ya, yb) in table.items():
            if ya or yb:
                s_at[i, j] = c.s_a
        if np.isnan(s_at).all():
            return comb
        h1, h2 = np.triu_indices(h, k=1)
        keep = (pred.owner[h1] != pred.owner[h2]) & ~np.isnan(s_at[pred.path[h1], pred.path[h2]])
        h1, h2 = h1[keep].astype(np.int64), h2[keep].astype(np.int64)
        if not len(h1):
            return comb
        assert pred.accel is not None
        accel = np.zeros(len(pred.accel)) if cfg.ppet_hold else pred.accel
        t1 = _arrival(s_at[pred.path[h1], pred.path[h2]] - pred.s[h1], pred.speed[h1], accel[h1])
        t2 = _arrival(s_at[pred.path[h2], pred.path[h1]] - pred.s[h2], pred.speed[h2], accel[h2])
        first = np.minimum(t1, t2)
        with np.errstate(invalid="ignore"):  # inf - inf: neither arrives
            near = (first <= cfg.ppet_horizon_s) & (np.abs(t1 - t2) <= cfg.ppet_s)
        h1, h2, first = h1[near], h2[near], first[near]
        have = set(zip(comb.h1.tolist(), comb.h2.tolist(), strict=True))
        new = [
            k
            for k, pair in enumerate(zip(h1.tolist(), h2.tolist(), strict=True))
            if pair not in have
        ]
        if not new:
            return comb
        return _union(pred, comb, h1[new], h2[new], first[new])

    def assess(
        self, pred: Predictions, positions: Mapping[int, tuple[float, float]] | None = None
    ) -> list[CollisionRisk]:
        """This tick's risks (crossing and merging by expectation, rear-end by the rule), each
        with its alarm level. ``positions``: every track's position now (id -> m), which lets
        the model leave out pairs that may be one vehicle (:class:`TwinPairs`); without them,
        every pair counts."""
        comb = colliding_combinations(pred, self.collision)
        if not self.rules:
            risks = risks_of(pred, comb)
        else:
            table = self._yield_table(pred)
            comb = self._ppet_combinations(pred, comb, table)
            factor, info = self._factors(pred, comb, table)
            risks = risks_of(pred, comb, factor)
            # Kind and yielder: those of the combination that weighs most in each pair.
            best: dict[tuple[int, int], tuple[float, str, int]] = {}
            assert pred.weight is not None
            contrib = pred.weight[comb.h1] * pred.weight[comb.h2] * factor
            for c, (kind, yrow) in enumerate(info):
                ida, idb = int(pred.owner[comb.h1[c]]), int(pred.owner[comb.h2[c]])
                key = (min(ida, idb), max(ida, idb))
                if key not in best or contrib[c] > best[key][0]:
                    best[key] = (
                        float(contrib[c]),
                        kind,
                        int(pred.owner[yrow]) if yrow >= 0 else -1,
                    )
            risks = [replace(r, kind=best[r.ids][1], yields=best[r.ids][2]) for r in risks]
        rear = rear_end_risks(pred, self.config, self.collision.d, self.path_map)
        by_ids = {r.ids: r for r in risks}
        for r in rear:
            other = by_ids.get(r.ids)
            if other is None or r.p > other.p:
                by_ids[r.ids] = r
        twins = self.twins.update(positions) if positions is not None else set()
        merged = sorted((r for r in by_ids.values() if r.ids not in twins), key=lambda r: r.ids)
        levels = self.alarm.update(merged)
        return [replace(r, level=levels[r.ids]) for r in merged]
