"""Our tracking metrics against the reference implementations, TrackEval and py-motmetrics,
on the same frames (installed with the peer trackers; skipped with the command otherwise)."""

from __future__ import annotations

import contextlib
import io
from typing import Any

import numpy as np
import pytest

from vtwin.common.evaluation import TrackingScorer

INSTALL = "pip install -e '.[peers]' && pip install --no-deps -r requirements-peers.txt"
D = 3.0
Scene = list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


def _scene(seed: int, n_frames: int = 60, n_obj: int = 6) -> Scene:
    """Vehicles on straight lines, seen 90% of frames, detected 85% with 0.8 m of noise, ids
    swapped or renewed now and then, and ghost tracks: far harder than the twin's traffic."""
    rng = np.random.default_rng(seed)
    pos, vel = rng.uniform(0, 30, (n_obj, 2)), rng.normal(0, 1.0, (n_obj, 2))
    tid = np.arange(n_obj) + 100
    frames = []
    for _ in range(n_frames):
        pos = pos + 0.1 * vel
        gi = np.flatnonzero(rng.random(n_obj) > 0.1)
        seen = np.flatnonzero(rng.random(n_obj) > 0.15)
        ti, txy = tid[seen].copy(), pos[seen] + rng.normal(0, 0.8, (len(seen), 2))
        if rng.random() < 0.05:
            i, j = rng.choice(n_obj, 2, replace=False)
            tid[[i, j]] = tid[[j, i]]
        if rng.random() < 0.05:
            tid[rng.integers(n_obj)] = tid.max() + 1
        if rng.random() < 0.3:
            ti, txy = np.append(ti, 999), np.vstack([txy, rng.uniform(0, 30, (1, 2))])
        frames.append((gi, pos[gi], ti, txy))
    return frames


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.hypot(*(a[:, None, :] - b[None, :, :]).transpose(2, 0, 1))


def _ours(frames: Scene) -> dict[str, float]:
    s = TrackingScorer(max_dist=D)
    for gi, gxy, ti, txy in frames:
        s.update(gi, gxy, ti, txy)
    return s.summary()


def _trackeval(frames: Scene) -> dict[str, Any]:
    with contextlib.redirect_stdout(io.StringIO()):  # it prints about optional datasets
        clear = pytest.importorskip("trackeval.metrics", reason=INSTALL).CLEAR
    gts = sorted({int(g) for f in frames for g in f[0]})
    trs = sorted({int(t) for f in frames for t in f[2]})
    gmap, tmap = {g: i for i, g in enumerate(gts)}, {t: i for i, t in enumerate(trs)}
    data = {
        "num_tracker_dets": sum(len(f[2]) for f in frames),
        "num_gt_dets": sum(len(f[0]) for f in frames),
        "num_gt_ids": len(gts),
        "num_tracker_ids": len(trs),
        "num_timesteps": len(frames),
        "gt_ids": [np.array([gmap[int(g)] for g in f[0]], dtype=int) for f in frames],
        "tracker_ids": [np.array([tmap[int(t)] for t in f[2]], dtype=int) for f in frames],
        # Similarity 1 - d / 2D: at least TrackEval's threshold 0.5 exactly within D metres.
        "similarity_scores": [np.clip(1 - _dist(f[1], f[3]) / (2 * D), 0, None) for f in frames],
    }
    return clear({"THRESHOLD": 0.5, "PRINT_CONFIG": False}).eval_sequence(data)


def _motmetrics(frames: Scene) -> dict[str, float]:
    mm = pytest.importorskip("motmetrics", reason=INSTALL)
    acc = mm.MOTAccumulator(auto_id=True)
    for gi, gxy, ti, txy in frames:
        d = _dist(gxy, txy)
        acc.update(list(gi), list(ti), np.where(d <= D, d, np.nan))
    names = ["mota", "idf1", "num_switches", "num_misses", "num_false_positives"]
    res = mm.metrics.create().compute(acc, metrics=names, name="scene")
    return {k: float(res[k].iloc[0]) for k in names}


def test_a_kept_match_is_not_traded_for_another() -> None:
    """Regression: last frame's still-valid matches went into one Hungarian solve with the
    rest, which dropped truth 1's match to track 1 to match truth 2 as well, and counted a
    switch instead of a miss and a false positive (MOTA 0.67 for CLEAR MOT's 0.33)."""
    s = TrackingScorer(max_dist=D)
    s.update([1], [[0.0, 0.0]], [1], [[0.0, 0.0]])
    # truth 1 still reaches track 1 (2 m) and track 2 (2.5 m); truth 2 reaches only track 1.
    s.update([1, 2], [[0.0, 0.0], [4.0, 0.0]], [1, 2], [[2.0, 0.0], [-2.5, 0.0]])
    got = s.summary()
    assert (got["false_negatives"], got["false_positives"], got["id_switches"]) == (1, 1, 0)
    assert got["mota"] == pytest.approx(1 - 2 / 3)


@pytest.mark.parametrize("seed", range(12))
def test_clear_mot_equals_trackeval(seed: int) -> None:
    frames = _scene(seed)
    ours, ref = _ours(frames), _trackeval(frames)
    assert ours["mota"] == pytest.approx(ref["MOTA"], abs=1e-12)
    assert (ours["false_negatives"], ours["false_positives"], ours["id_switches"]) == (
        ref["CLR_FN"], ref["CLR_FP"], ref["IDSW"]
    )  # fmt: skip


def test_clear_mot_and_idf1_equal_motmetrics_where_the_references_agree() -> None:
    """py-motmetrics continues a truth's match from any earlier frame, TrackEval (and the
    CLEAR MOT paper) only from the previous one; where the two agree on MOTA, ours equals
    both, and IDF1 equals py-motmetrics' on every scene."""
    agree = 0
    for seed in range(12):
        frames = _scene(seed)
        ours, mm, te = _ours(frames), _motmetrics(frames), _trackeval(frames)
        assert ours["idf1"] == pytest.approx(mm["idf1"], abs=1e-12), seed
        if abs(mm["mota"] - te["MOTA"]) < 1e-12:
            agree += 1
            assert ours["mota"] == pytest.approx(mm["mota"], abs=1e-12), seed
            assert ours["id_switches"] == mm["num_switches"], seed
    assert agree >= 6, agree  # the comparison is not vacuous
