"""The committed ONNX detector through onnxruntime on a committed render it never saw."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.helpers import vtwin
from vtwin.common.detection import Detector
from vtwin.common.evaluation import box_iou
from vtwin.services.detector import default_model

pytestmark = pytest.mark.integration

DATA = Path(__file__).resolve().parents[1] / "data"


def test_the_committed_model_finds_every_vehicle_of_a_held_out_render() -> None:
    det = Detector(default_model())
    assert (det.height, det.width, det.num_classes) == (256, 416, 3)
    assert det.class_names == ("car", "van", "bus")
    img = cv2.imread(str(DATA / "render_rand7.jpg"))
    truth = json.loads((DATA / "render_rand7.json").read_text())
    boxes = np.array(truth["boxes"])
    out = det(img)
    assert len(out) == len(boxes) == 8
    iou = box_iou(boxes, out.boxes)
    assert np.all(iou.max(axis=1) >= 0.7), iou.max(axis=1)
    # One detection per vehicle: the best match of each truth box is a different detection.
    assert len(set(iou.argmax(axis=1).tolist())) == len(boxes)


def test_the_model_is_small_and_has_the_yolo_layout() -> None:
    model = default_model()
    assert model.stat().st_size <= 10 * 1024 * 1024
    det = Detector(model)
    raw, _ = det.raw(np.zeros((720, 1280, 3), np.uint8))
    assert raw.shape[:2] == (1, 4 + 3)
    assert np.all((raw[0, 4:] >= 0) & (raw[0, 4:] <= 1))  # sigmoid scores
    card = json.loads(model.with_suffix(".json").read_text())
    assert card["parameters"] <= 2_000_000
    assert card["held_out"]["map50"] >= 0.9


@pytest.mark.slow
def test_bench_detector_prints_the_documented_json() -> None:
    res = vtwin("bench", "detector", "--json", "--quick", timeout=600)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    for key in ("fps_1thread", "yolo11n_fps_1thread", "input", "map50"):
        assert key in out
    assert out["fps_1thread"] > 0 and out["yolo11n_fps_1thread"] > 0
    assert out["input"] == [256, 416] and 0 <= out["map50"] <= 1
