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

Detection metrics follow COCO: per class, detections of all images sorted by score are matched
greedily to the unmatched true box of highest IoU; a detection whose best match is an *ignored*
box (too little visible or too small to count) is neither right nor wrong; AP is the area under
the interpolated precision envelope sampled at 101 recall points.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from vtwin.common.collision import time_to_collision

__all__ = [
    "CollisionOutcome",
    "DetectionScorer",
    "average_precision",
    "box_iou",
    "TrackingScorer",
    "assign_frame",
    "min_time_to_collision",
    "post_encroachment",
    "summarise_collisions",
    "sweep_thresholds",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
ALPHAS = np.arange(0.05, 0.96, 0.05)


def _dist(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.asarray(
        np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1]), dtype=np.float64
    )


def post_encroachment(
    a_t: ArrayLike, a_xy: ArrayLike, b_t: ArrayLike, b_xy: ArrayLike, radius: float = 1.5
) -> float | None:
    """The true post-encroachment time of two vehicles' courses: the least time between one
    and the other passing the same spot (points of the two courses within ``radius`` metres),
    seconds; None where the courses never come that close (neither was ever where the other
    had been or would be). ``a_t`` (N,) and ``a_xy`` (N, 2): one vehicle's times and
    positions; ``b_t``, ``b_xy`` the other's."""
    ta, xa = np.asarray(a_t, np.float64).ravel(), np.asarray(a_xy, np.float64).reshape(-1, 2)
    tb, xb = np.asarray(b_t, np.float64).ravel(), np.asarray(b_xy, np.float64).reshape(-1, 2)
    if len(ta) != len(xa) or len(tb) != len(xb):
        raise ValueError("each course needs one time per position")
    best = np.inf
    for lo in range(0, len(xa), 512):  # bounded memory on long courses
        near = _dist(xa[lo : lo + 512], xb) <= radius
        if near.any():
            i, j = np.nonzero(near)
            best = min(best, float(np.min(np.abs(ta[lo + i] - tb[j]))))
    return None if not np.isfinite(best) else best


def min_time_to_collision(
    a_t: ArrayLike, a_pose: ArrayLike, b_t: ArrayLike, b_pose: ArrayLike, radius: float
) -> float | None:
    """The smallest constant-velocity time to collision of two vehicles (centres within
    ``radius`` metres) over the times both are seen, seconds; None where they never are at
    once or never close. ``a_t`` (N,) times; ``a_pose`` (N, 4) rows ``x, y, heading rad CCW
    from +x, speed m/s``; the same for ``b``."""
    ta, tb = np.asarray(a_t, np.float64).ravel(), np.asarray(b_t, np.float64).ravel()
    pa, pb = np.asarray(a_pose, np.float64), np.asarray(b_pose, np.float64)
    common, ia, ib = np.intersect1d(ta, tb, return_indices=True)
    if not len(common):
        return None
    va = pa[ia, 3:4] * np.column_stack([np.cos(pa[ia, 2]), np.sin(pa[ia, 2])])
    vb = pb[ib, 3:4] * np.column_stack([np.cos(pb[ib, 2]), np.sin(pb[ib, 2])])
    ttc = time_to_collision(pb[ib, :2] - pa[ia, :2], vb - va, radius)
    finite = ttc[np.isfinite(ttc)]
    return float(finite.min()) if len(finite) else None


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


Frame = tuple[IntArray, IntArray, FloatArray]


@dataclass
class TrackingScorer:
    """Accumulates frames; :meth:`summary` gives MOTA, IDF1, HOTA and their parts.

    Frames are kept in *blocks*, one per scenario (:meth:`absorb` adds another scorer's
    blocks): ids of different blocks never meet, so each metric's global matching is solved
    per block and the counts are summed, which is exact and keeps a 100-scenario suite's
    assignment problems scenario-sized."""

    max_dist: float = 3.0
    _blocks: list[list[Frame]] = field(default_factory=lambda: [[]])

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
        self._blocks[-1].append((gi, ti, d))

    def absorb(self, other: TrackingScorer) -> None:
        """Add another scenario's frames as blocks of their own (each scenario numbers its
        vehicles and tracks from scratch, so its ids are kept apart)."""
        blocks = [b for b in other._blocks if b]
        if not self._blocks[-1]:
            self._blocks.pop()
        self._blocks.extend(blocks)
        self._blocks.append([])

    def summary(self) -> dict[str, float]:
        blocks = [b for b in self._blocks if b]
        out = self._clear(blocks)
        out.update(self._idf1(blocks))
        out.update(self._hota(blocks))
        return out

    def _clear(self, blocks: list[list[Frame]]) -> dict[str, float]:
        gt = fp = fn = idsw = matches = 0
        dist_sum = 0.0
        for frames in blocks:
            last: dict[int, int] = {}  # truth id -> track id of its last match (any frame)
            prev_frame: dict[int, int] = {}  # truth id -> its match in the previous frame
            for gi, ti, d in frames:
                gt += len(gi)
                if not len(gi) or not len(ti):
                    fn += len(gi)
                    fp += len(ti)
                    prev_frame = {}
                    continue
                ok = d <= self.max_dist
                # CLEAR MOT: a match of the previous frame that is still within reach stands;
                # only the rest are matched afresh (in one joint solve, a kept pair could be
                # traded for one more match elsewhere, hiding that truth's switch). Switches
                # count against a truth's last match in any frame (as TrackEval does).
                kept_r, kept_c = [], []
                for row, g in enumerate(gi):
                    prev = prev_frame.get(int(g))
                    if prev is not None:
                        cols = np.flatnonzero(ti == prev)
                        if len(cols) and ok[row, cols[0]]:
                            kept_r.append(row)
                            kept_c.append(int(cols[0]))
                free_r = np.setdiff1d(np.arange(len(gi)), kept_r)
                free_c = np.setdiff1d(np.arange(len(ti)), kept_c)
                sub = np.where(ok[np.ix_(free_r, free_c)], d[np.ix_(free_r, free_c)], 1e9)
                fr, fc = linear_sum_assignment(sub)
                fresh = ok[free_r[fr], free_c[fc]]
                r = np.concatenate([np.asarray(kept_r, dtype=np.int64), free_r[fr][fresh]])
                c = np.concatenate([np.asarray(kept_c, dtype=np.int64), free_c[fc][fresh]])
                prev_frame = {}
                for rr, cc in zip(r, c, strict=True):
                    g, t = int(gi[rr]), int(ti[cc])
                    if g in last and last[g] != t:
                        idsw += 1
                    last[g] = t
                    prev_frame[g] = t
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

    def _idf1(self, blocks: list[list[Frame]]) -> dict[str, float]:
        idtp = total_gt = total_tr = 0
        for frames in blocks:
            co: dict[tuple[int, int], int] = defaultdict(int)
            n_gt: dict[int, int] = defaultdict(int)
            n_tr: dict[int, int] = defaultdict(int)
            for gi, ti, d in frames:
                for g in gi:
                    n_gt[int(g)] += 1
                for t in ti:
                    n_tr[int(t)] += 1
                rows, cols = np.nonzero(d <= self.max_dist)
                for r, c in zip(rows, cols, strict=True):
                    co[(int(gi[r]), int(ti[c]))] += 1
            total_gt += sum(n_gt.values())
            total_tr += sum(n_tr.values())
            if co:
                gpos = {g: k for k, g in enumerate(sorted(n_gt))}
                tpos = {t: k for k, t in enumerate(sorted(n_tr))}
                m = np.zeros((len(gpos), len(tpos)))
                for (g, t), n in co.items():
                    m[gpos[g], tpos[t]] = n
                r, c = linear_sum_assignment(-m)
                idtp += int(m[r, c].sum())
        if not total_gt and not total_tr:
            return {"idf1": float("nan"), "idp": float("nan"), "idr": float("nan")}
        return {
            "idf1": 2 * idtp / (total_gt + total_tr),
            "idp": idtp / total_tr if total_tr else float("nan"),
            "idr": idtp / total_gt if total_gt else float("nan"),
        }

    def _hota(self, blocks: list[list[Frame]]) -> dict[str, float]:
        tp = np.zeros(len(ALPHAS))
        fn = np.zeros(len(ALPHAS))
        fp = np.zeros(len(ALPHAS))
        ass_sum = np.zeros(len(ALPHAS))  # sum over matches of their association IoU
        any_ids = False
        for block in blocks:
            frames = [(gi, ti, np.clip(1.0 - d / self.max_dist, 0.0, 1.0)) for gi, ti, d in block]
            gids = sorted({int(g) for gi, _, _ in frames for g in gi})
            tids = sorted({int(t) for _, ti, _ in frames for t in ti})
            any_ids = any_ids or bool(gids or tids)
            if not gids or not tids:
                fn += sum(len(gi) for gi, _, _ in frames)
                fp += sum(len(ti) for _, ti, _ in frames)
                continue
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
            for a in range(len(ALPHAS)):
                mc = match_count[a]
                ass_iou = mc / np.maximum(g_count + t_count - mc, 1e-12)
                ass_sum[a] += float((mc * ass_iou).sum())
        if not any_ids:
            return {"hota": float("nan"), "deta": 0.0, "assa": 0.0}
        det = tp / np.maximum(tp + fn + fp, 1e-12)
        ass = ass_sum / np.maximum(tp, 1e-12)
        return {
            "hota": float(np.mean(np.sqrt(det * ass))),
            "deta": float(np.mean(det)),
            "assa": float(np.mean(ass)),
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
    max_p: dict[tuple[int, int], float] = field(default_factory=dict)
    # Per pair, the first time each p level was reached: (t, p) with p rising, for sweeps.
    rises: dict[tuple[int, int], list[tuple[float, float]]] = field(default_factory=dict)

    def record(self, pair: tuple[int, int], t: float, p: float) -> None:
        """A risk of ``p`` for a truth pair at time ``t`` (kept only where p rises)."""
        if p <= self.max_p.get(pair, 0.0):
            return
        self.max_p[pair] = p
        self.rises.setdefault(pair, []).append((t, p))

    def first_at(self, pair: tuple[int, int], threshold: float) -> float | None:
        """First time the pair's p reached ``threshold``, if it did."""
        for t, p in self.rises.get(pair, []):
            if p >= threshold:
                return t
        return None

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


def sweep_thresholds(
    outcomes: Sequence[CollisionOutcome], thresholds: Sequence[float]
) -> list[dict[str, float]]:
    """Detection rate, false-alarm rate and median lead time at each alarm threshold, from the
    risks recorded with :meth:`CollisionOutcome.record` (what the ROC-like plot shows)."""
    rows = []
    safe = [o for o in outcomes if o.label == "safe"]
    for thr in thresholds:
        n = hit = 0
        leads = []
        for o in outcomes:
            for pair, contact in o.contacts.items():
                n += 1
                first = o.first_at(pair, thr)
                if first is not None and first < contact:
                    hit += 1
                    leads.append(contact - first)
        fa = sum(
            1
            for o in safe
            if any(p not in o.contacts and o.first_at(p, thr) is not None for p in o.rises)
        )
        rows.append(
            {
                "threshold": float(thr),
                "collision_recall": hit / n if n else float("nan"),
                "false_alarm_rate": fa / len(safe) if safe else float("nan"),
                "median_lead_s": float(np.median(leads)) if leads else float("nan"),
            }
        )
    return rows


# ---- detection -----------------------------------------------------------------------------------


def box_iou(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """IoU matrix ``(len(a), len(b))`` of boxes ``x1, y1, x2, y2``."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(axis=2)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0, None).prod(axis=1)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0, None).prod(axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.asarray(np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0), dtype=np.float64)


def average_precision(scores: ArrayLike, correct: ArrayLike, n_truth: int) -> float:
    """COCO 101-point interpolated AP of detections with ``scores`` and right/wrong flags."""
    if n_truth == 0:
        return float("nan")
    s = np.asarray(scores, dtype=np.float64)
    c = np.asarray(correct, dtype=bool)
    if len(s) == 0:
        return 0.0
    order = np.argsort(-s, kind="stable")
    tp = np.cumsum(c[order])
    fp = np.cumsum(~c[order])
    recall = tp / n_truth
    precision = tp / np.maximum(tp + fp, 1)
    # Precision envelope: best precision at this recall or any higher one.
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    points = np.linspace(0.0, 1.0, 101)
    idx = np.searchsorted(recall, points, side="left")
    vals = np.where(idx < len(envelope), envelope[np.minimum(idx, len(envelope) - 1)], 0.0)
    return float(vals.mean())


IOU_THRESHOLDS = tuple(round(0.5 + 0.05 * k, 2) for k in range(10))


@dataclass
class DetectionScorer:
    """Collects detections and true boxes image by image; reports mAP and recall.

    ``class_agnostic`` scores every box as one class, ``vehicle``.
    """

    class_agnostic: bool = False
    _images: list[tuple[FloatArray, FloatArray, IntArray, FloatArray, IntArray, BoolArray]] = field(
        default_factory=list
    )

    def add(
        self,
        boxes: ArrayLike,
        scores: ArrayLike,
        classes: ArrayLike,
        true_boxes: ArrayLike,
        true_classes: ArrayLike,
        ignore: ArrayLike | None = None,
    ) -> None:
        """One image: detections and true boxes; ``ignore`` marks true boxes that do not count."""
        tb = np.asarray(true_boxes, dtype=np.float64).reshape(-1, 4)
        ig = np.zeros(len(tb), bool) if ignore is None else np.asarray(ignore, dtype=bool)
        self._images.append(
            (
                np.asarray(boxes, dtype=np.float64).reshape(-1, 4),
                np.asarray(scores, dtype=np.float64).reshape(-1),
                np.asarray(classes, dtype=np.int64).reshape(-1),
                tb,
                np.asarray(true_classes, dtype=np.int64).reshape(-1),
                ig,
            )
        )

    def _match(self, cls: int | None, thr: float) -> tuple[FloatArray, BoolArray, BoolArray, int]:
        """Scores, right flags, counted flags of every detection of ``cls``, and the truths."""
        all_s, all_c, all_k = [], [], []
        n_truth = 0
        for boxes, scores, classes, tb, tc, ig in self._images:
            d_sel = np.ones(len(boxes), bool) if cls is None else classes == cls
            t_sel = np.ones(len(tb), bool) if cls is None else tc == cls
            db, ds = boxes[d_sel], scores[d_sel]
            gb, gi = tb[t_sel], ig[t_sel]
            n_truth += int((~gi).sum())
            # Counted truths first, so a detection prefers them over ignored ones (as COCO).
            g_order = np.argsort(gi, kind="stable")
            gb, gi = gb[g_order], gi[g_order]
            iou = box_iou(db, gb)
            used = np.zeros(len(gb), bool)
            right = np.zeros(len(db), bool)
            counted = np.ones(len(db), bool)
            for d in np.argsort(-ds, kind="stable"):
                row = iou[d]
                # The unused counted truth of highest IoU (>= thr); only if there is none, the
                # ignored truth of highest IoU (ignored ones may match many). Ties: the last.
                cand = ~gi & ~used & (row >= thr)
                if not cand.any():
                    cand = gi & (row >= thr)
                    if not cand.any():
                        continue
                best = int(np.flatnonzero(cand & (row == row[cand].max()))[-1])
                if gi[best]:
                    counted[d] = False
                else:
                    used[best] = True
                    right[d] = True
            all_s.append(ds)
            all_c.append(right)
            all_k.append(counted)
        if not all_s:
            return np.zeros(0), np.zeros(0, bool), np.zeros(0, bool), 0
        return np.concatenate(all_s), np.concatenate(all_c), np.concatenate(all_k), n_truth

    def absorb(self, other: DetectionScorer) -> None:
        """Add another scorer's images (e.g. one scenario's) to this one."""
        self._images.extend(other._images)

    def classes(self) -> list[int]:
        found: set[int] = set()
        for _, _, _, _, tc, ig in self._images:
            found.update(int(c) for c in tc[~ig])
        return sorted(found)

    def ap(self, thr: float, cls: int | None = None) -> float:
        s, right, counted, n = self._match(cls, thr)
        return average_precision(s[counted], right[counted], n)

    def summary(self, score_threshold: float = 0.0) -> dict[str, float]:
        """``map50``, ``map50_95`` (mean over classes, or one class if agnostic) and ``recall``
        at IoU 0.5 of detections scoring at least ``score_threshold``."""
        groups: list[int | None] = [None] if self.class_agnostic else list(self.classes())
        map50 = float(np.nanmean([self.ap(0.5, c) for c in groups])) if groups else float("nan")
        map_all = (
            float(np.nanmean([[self.ap(t, c) for t in IOU_THRESHOLDS] for c in groups]))
            if groups
            else float("nan")
        )
        s, right, _, n = self._match(None, 0.5)
        recall = float(right[s >= score_threshold].sum() / n) if n else float("nan")
        return {"map50": map50, "map50_95": map_all, "recall": recall, "truths": float(n)}
