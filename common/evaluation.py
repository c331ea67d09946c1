"""Metrics against ground truth: collision warnings, and tracking quality in world coordinates.

Tracking metrics use centre distance on the ground plane, not box overlap:

* **MOTA** (CLEAR MOT): per frame, Hungarian matching of tracks to true vehicles within
  ``max_dist`` metres, keeping last frame's matches where still valid; ``1 - (FN + FP + IDSW) /
  GT``.
* **IDF1**: global one-to-one assignment of track ids to truth ids maximising the frames they are
  within ``max_dist`` of each other; ``2 IDTP / (GT + predictions)``.
* **HOTA** (Luiten et al. 2021), with similarity ``max(0, 1 - d / max_dist)``: geometric mean of
  detection and association accuracy, averaged over the localisation thresholds
  0.05, 0.10, ..., 0.95, matching with the global alignment score as in the reference code.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

__all__ = [
    "CollisionOutcome",
    "TrackingScorer",
    "assign_frame",
    "summarise_collisions",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
ALPHAS = np.arange(0.05, 0.96, 0.05)


def _dist(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.asarray(
        np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1]), dtype=np.float64
    )


def assign_frame(
    truth_xy: ArrayLike, track_xy: ArrayLike, max_dist: float
) -> tuple[IntArray, IntArray]:
    """Hungarian matching of truth rows to track rows within ``max_dist`` metres."""
    a = np.asarray(truth_xy, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(track_xy, dtype=np.float64).reshape(-1, 2)
    if not len(a) or not len(b):
        e = np.zeros(0, dtype=np.int64)
        return e, e.copy()
    d = _dist(a, b)
    r, c = linear_sum_assignment(np.where(d <= max_dist, d, 1e9))
    ok = d[r, c] <= max_dist
    return r[ok].astype(np.int64), c[ok].astype(np.int64)


@dataclass
class TrackingScorer:
    """Accumulates frames; :meth:`summary` gives MOTA, IDF1, HOTA and their parts."""

    max_dist: float = 3.0
    _frames: list[tuple[IntArray, IntArray, FloatArray]] = field(default_factory=list)

    def update(
        self, truth_ids: ArrayLike, truth_xy: ArrayLike, track_ids: ArrayLike, track_xy: ArrayLike
    ) -> None:
        """One frame: true vehicles that could be seen, and the tracks reported."""
        gi = np.asarray(truth_ids, dtype=np.int64).reshape(-1)
        ti = np.asarray(track_ids, dtype=np.int64).reshape(-1)
        d = _dist(
            np.asarray(truth_xy, dtype=np.float64).reshape(-1, 2),
            np.asarray(track_xy, dtype=np.float64).reshape(-1, 2),
        )
        self._frames.append((gi, ti, d))

    def absorb(self, other: TrackingScorer) -> None:
        """Add another scenario's frames; its ids are kept apart from those already here
        (each scenario numbers its vehicles and tracks from scratch)."""
        base = 1 + max(
            (int(max(g.max(initial=0), t.max(initial=0))) for g, t, _ in self._frames), default=0
        )
        for gi, ti, d in other._frames:
            self._frames.append((gi + base, ti + base, d))

    def summary(self) -> dict[str, float]:
        out = self._clear()
        out.update(self._idf1())
        out.update(self._hota())
        return out

    def _clear(self) -> dict[str, float]:
        gt = fp = fn = idsw = matches = 0
        dist_sum = 0.0
        last: dict[int, int] = {}  # truth id -> track id of its last match
        for gi, ti, d in self._frames:
            gt += len(gi)
            if not len(gi) or not len(ti):
                fn += len(gi)
                fp += len(ti)
                continue
            ok = d <= self.max_dist
            cost = np.where(ok, d, 1e9)
            # Keep last frame's pairs that are still within reach (CLEAR MOT).
            for r, g in enumerate(gi):
                prev = last.get(int(g))
                if prev is not None:
                    cols = np.flatnonzero(ti == prev)
                    if len(cols) and ok[r, cols[0]]:
                        cost[r, cols[0]] = -1.0
            r, c = linear_sum_assignment(cost)
            keep = ok[r, c]
            r, c = r[keep], c[keep]
            for rr, cc in zip(r, c, strict=True):
                g, t = int(gi[rr]), int(ti[cc])
                if g in last and last[g] != t:
                    idsw += 1
                last[g] = t
                dist_sum += float(d[rr, cc])
            matches += len(r)
            fn += len(gi) - len(r)
            fp += len(ti) - len(r)
        mota = 1.0 - (fn + fp + idsw) / gt if gt else float("nan")
        return {
            "mota": mota,
            "motp_m": dist_sum / matches if matches else float("nan"),
            "gt_frames": float(gt),
            "false_negatives": float(fn),
            "false_positives": float(fp),
            "id_switches": float(idsw),
        }

    def _idf1(self) -> dict[str, float]:
        co: dict[tuple[int, int], int] = defaultdict(int)
        n_gt: dict[int, int] = defaultdict(int)
        n_tr: dict[int, int] = defaultdict(int)
        for gi, ti, d in self._frames:
            for g in gi:
                n_gt[int(g)] += 1
            for t in ti:
                n_tr[int(t)] += 1
            rows, cols = np.nonzero(d <= self.max_dist)
            for r, c in zip(rows, cols, strict=True):
                co[(int(gi[r]), int(ti[c]))] += 1
        total_gt, total_tr = sum(n_gt.values()), sum(n_tr.values())
        if not total_gt and not total_tr:
            return {"idf1": float("nan"), "idp": float("nan"), "idr": float("nan")}
        gids, tids = sorted(n_gt), sorted(n_tr)
        idtp = 0
        if gids and tids and co:
            m = np.zeros((len(gids), len(tids)))
            gpos = {g: k for k, g in enumerate(gids)}
            tpos = {t: k for k, t in enumerate(tids)}
            for (g, t), n in co.items():
                m[gpos[g], tpos[t]] = n
            r, c = linear_sum_assignment(-m)
            idtp = int(m[r, c].sum())
        return {
            "idf1": 2 * idtp / (total_gt + total_tr) if total_gt + total_tr else float("nan"),
            "idp": idtp / total_tr if total_tr else float("nan"),
            "idr": idtp / total_gt if total_gt else float("nan"),
        }

    def _hota(self) -> dict[str, float]:
        frames = [
            (gi, ti, np.clip(1.0 - d / self.max_dist, 0.0, 1.0)) for gi, ti, d in self._frames
        ]
        gids = sorted({int(g) for gi, _, _ in frames for g in gi})
        tids = sorted({int(t) for _, ti, _ in frames for t in ti})
        if not gids or not tids:
            return {"hota": 0.0 if gids or tids else float("nan"), "deta": 0.0, "assa": 0.0}
        gpos = {g: k for k, g in enumerate(gids)}
        tpos = {t: k for k, t in enumerate(tids)}
        # Global alignment score: how consistently each (truth, track) pair is similar.
        pot = np.zeros((len(gids), len(tids)))
        g_count = np.zeros((len(gids), 1))
        t_count = np.zeros((1, len(tids)))
        for gi, ti, s in frames:
            if not len(gi) or not len(ti):
                g_count[[gpos[int(g)] for g in gi], 0] += 1
                t_count[0, [tpos[int(t)] for t in ti]] += 1
                continue
            rows = np.array([gpos[int(g)] for g in gi])
            cols = np.array([tpos[int(t)] for t in ti])
            denom = s.sum(axis=0, keepdims=True) + s.sum(axis=1, keepdims=True) - s
            with np.errstate(divide="ignore", invalid="ignore"):
                pot[np.ix_(rows, cols)] += np.where(denom > 0, s / denom, 0.0)
            g_count[rows, 0] += 1
            t_count[0, cols] += 1
        gas = pot / np.maximum(g_count + t_count - pot, 1e-12)
        tp = np.zeros(len(ALPHAS))
        fn = np.zeros(len(ALPHAS))
        fp = np.zeros(len(ALPHAS))
        match_count = np.zeros((len(ALPHAS), len(gids), len(tids)))
        for gi, ti, s in frames:
            if not len(gi) or not len(ti):
                fn += len(gi)
                fp += len(ti)
                continue
            rows = np.array([gpos[int(g)] for g in gi])
            cols = np.array([tpos[int(t)] for t in ti])
            score = gas[np.ix_(rows, cols)] * s
            r, c = linear_sum_assignment(-score)
            for a, alpha in enumerate(ALPHAS):
                ok = s[r, c] >= alpha - 1e-12
                n = int(ok.sum())
                tp[a] += n
                fn[a] += len(gi) - n
                fp[a] += len(ti) - n
                match_count[a, rows[r[ok]], cols[c[ok]]] += 1
        hota, deta, assa = [], [], []
        for a in range(len(ALPHAS)):
            det = tp[a] / max(tp[a] + fn[a] + fp[a], 1e-12)
            mc = match_count[a]
            ass_iou = mc / np.maximum(g_count + t_count - mc, 1e-12)
            ass = float((mc * ass_iou).sum() / max(tp[a], 1e-12))
            hota.append(np.sqrt(det * ass))
            deta.append(det)
            assa.append(ass)
        return {
            "hota": float(np.mean(hota)),
            "deta": float(np.mean(deta)),
            "assa": float(np.mean(assa)),
        }


@dataclass
class CollisionOutcome:
    """One scenario's truth and warnings.

    Attributes:
        id, label: scenario id and "collision" or "safe".
        contacts: true collisions seen by a camera: ``{(a, b): first contact time}``.
        first_warning: first time each truth pair was warned at or above the threshold.
        first_any: first time each truth pair had any ``p > 0``.
        warnings: warning events (pair-ticks at or above the threshold, any pair).
        false_warnings: warning events on pairs that never collide.
        vehicle_minutes: minutes of vehicles seen, summed.
    """

    id: str
    label: str
    contacts: dict[tuple[int, int], float]
    first_warning: dict[tuple[int, int], float] = field(default_factory=dict)
    first_any: dict[tuple[int, int], float] = field(default_factory=dict)
    warnings: int = 0
    false_warnings: int = 0
    false_pairs: set[tuple[int, int]] = field(default_factory=set)
    vehicle_minutes: float = 0.0

    def warned_before(self, pair: tuple[int, int], any_p: bool = False) -> float | None:
        """Lead time (s) if the pair was warned before contact, else None."""
        first = (self.first_any if any_p else self.first_warning).get(pair)
        t = self.contacts[pair]
        return t - first if first is not None and first < t else None


def summarise_collisions(outcomes: Sequence[CollisionOutcome]) -> dict[str, float]:
    """Detection rate, false alarms and lead times over scenarios."""
    leads: list[float] = []
    n_col = hit = hit_any = 0
    safe = [o for o in outcomes if o.label == "safe"]
    for o in outcomes:
        for pair in o.contacts:
            n_col += 1
            lead = o.warned_before(pair)
            if lead is not None:
                hit += 1
                leads.append(lead)
            if o.warned_before(pair, any_p=True) is not None:
                hit_any += 1
    false_alarm = sum(1 for o in safe if o.false_pairs)
    vm = sum(o.vehicle_minutes for o in outcomes)
    return {
        "collisions": float(n_col),
        "collision_recall": hit / n_col if n_col else float("nan"),
        "collision_recall_any_p": hit_any / n_col if n_col else float("nan"),
        "false_alarm_rate": false_alarm / len(safe) if safe else float("nan"),
        "false_warning_pairs_per_vehicle_minute": (
            sum(len(o.false_pairs) for o in outcomes) / vm if vm else float("nan")
        ),
        "median_lead_s": float(np.median(leads)) if leads else float("nan"),
        "p10_lead_s": float(np.percentile(leads, 10)) if leads else float("nan"),
    }
