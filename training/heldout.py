"""Scores an ONNX detector on a rendered detection set (held-out renders by default).

Counted truths are vehicles at least ``min_visible`` visible whose box is at least
``min_side_px`` source pixels on its short side (the tracker's ``min_box_px`` drops smaller
boxes anyway); the others are ignore regions: a detection there is neither right nor wrong.
mAP uses every detection down to score 0.01 (as COCO); recall counts only those at or above
the detector's operating threshold.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vtwin.common.detection import Detector, DetectorConfig
from vtwin.common.evaluation import DetectionScorer
from vtwin.training.dataset import DetectionSet

__all__ = ["score_detector"]


def score_detector(
    model: Path,
    data: DetectionSet,
    config: DetectorConfig | None = None,
    min_visible: float = 0.5,
    min_side_px: float = 14.0,
) -> dict[str, Any]:
    """mAP@0.5, mAP@0.5:0.95 (class-agnostic ``vehicle`` and mean over classes) and recall."""
    config = config or DetectorConfig()
    det = Detector(model, replace(config, score_threshold=min(0.01, config.score_threshold)))
    agnostic = DetectionScorer(class_agnostic=True)
    per_class = DetectionScorer(class_agnostic=False)
    min_side = min_side_px * data.scale
    times = []
    for k in range(len(data.images)):
        boxes, classes, vis = data.targets(k)
        t0 = time.perf_counter()
        d = det(data.images[k])
        times.append(time.perf_counter() - t0)
        side = np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
        ignore = (vis < min_visible) | (side < min_side)
        pred_cls = d.classes
        agnostic.add(d.boxes, d.scores, pred_cls, boxes, classes, ignore)
        per_class.add(d.boxes, d.scores, pred_cls, boxes, classes, ignore)
    a = agnostic.summary(config.score_threshold)
    c = per_class.summary(config.score_threshold)
    return {
        "map50": round(a["map50"], 4),
        "map50_95": round(a["map50_95"], 4),
        "recall": round(a["recall"], 4),
        "class_map50": round(c["map50"], 4),
        "class_map50_95": round(c["map50_95"], 4),
        "truths": int(a["truths"]),
        "images": len(data.images),
        "score_threshold": config.score_threshold,
        "ms_per_image": round(1000 * float(np.median(times)), 2),
    }
