"""``vtwin bench detector``: frames per second of our detector and of a YOLO11n-shaped network
at the same input size, and of our INT8 version and the lite detector (float and INT8), all on
onnxruntime with one intra-op thread, measured in one run on the same rendered 1280x720 frames
(letterbox + inference + decode + NMS); and mAP@0.5 and input size of each on held-out
renders."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from vtwin.benchmarks import add_json_argument, print_result
from vtwin.common.detection import Detector, DetectorConfig
from vtwin.models import model_path

__all__ = ["add_parser", "measure", "run"]


def _fps(det: Detector, frames: list[np.ndarray], n: int) -> tuple[float, float]:
    for f in frames[:3]:
        det(f)
    t0 = time.perf_counter()
    for k in range(n):
        det(frames[k % len(frames)])
    full = (time.perf_counter() - t0) / n
    x, _ = det.preprocess(frames[0])
    t0 = time.perf_counter()
    for _ in range(n):
        det.session.run(None, {det.input_name: x})
    infer = (time.perf_counter() - t0) / n
    return 1.0 / full, 1000.0 * infer


FRAMES = 100


def measure(
    model: Path,
    frames: int = FRAMES,
    quick: bool = False,
    beside: dict[str, Path] | None = None,
) -> dict[str, Any]:
    """``model`` against a YOLO11n-shaped network, and against the models ``beside`` it (by
    key: ``int8`` for its INT8 version, ``lite`` ...), all timed in this run."""
    import dataclasses

    from vtwin.benchmarks.yolo11n import build_yolo11n
    from vtwin.training.dataset import HELD_OUT, build_dataset
    from vtwin.training.heldout import score_detector

    others = beside or {}
    cfg = DetectorConfig(threads=1)
    ours = Detector(model, cfg)
    spec = HELD_OUT
    if quick:
        spec = dataclasses.replace(HELD_OUT, sites=(("rand", 7),), scenes_per_site=2)
        frames = min(frames, 20)
    held = build_dataset(spec, Path.home() / ".cache" / "vtwin" / "detector", progress=False)
    # Source-size frames for timing: held-out renders back at 1280x720, as a camera sends them.
    import cv2

    src_h, src_w = spec.source_hw
    pick = np.linspace(0, len(held.images) - 1, min(10, len(held.images))).astype(int)
    imgs = [
        cv2.resize(
            held.images[k], (src_w, int(src_w * held.images.shape[1] / held.images.shape[2]))
        )
        for k in pick
    ]
    with tempfile.TemporaryDirectory() as tmp:
        ref = Detector(build_yolo11n(Path(tmp) / "yolo11n.onnx", ours.height, ours.width), cfg)
        fps, ms = _fps(ours, imgs, frames)
        ref_fps, ref_ms = _fps(ref, imgs, frames)
        dets = {k: Detector(p, cfg) for k, p in others.items()}
        timed = {k: _fps(d, imgs, frames) for k, d in dets.items()}
    scores = score_detector(model, held)
    extra: dict[str, Any] = {}
    for key, path in others.items():
        o_fps, o_ms = timed[key]
        o_scores = score_detector(path, held)
        extra[key] = {
            "model": path.name,
            "input": [dets[key].height, dets[key].width],
            "fps_1thread": round(o_fps, 1),
            "inference_ms": round(o_ms, 2),
            "speedup_vs_float": round(o_fps / fps, 2),
            "map50": o_scores["map50"],
            "map50_95": o_scores["map50_95"],
            "recall": o_scores["recall"],
            "map50_loss": round(scores["map50"] - o_scores["map50"], 4),
        }
    return {
        "fps_1thread": round(fps, 1),
        "yolo11n_fps_1thread": round(ref_fps, 1),
        "speedup_vs_yolo11n": round(fps / ref_fps, 2),
        "input": [ours.height, ours.width],
        "map50": scores["map50"],
        "map50_95": scores["map50_95"],
        "recall": scores["recall"],
        "inference_ms": round(ms, 2),
        "yolo11n_inference_ms": round(ref_ms, 2),
        "held_out_images": scores["images"],
        "held_out_truths": scores["truths"],
        **extra,
    }


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "detector",
        help="our detector vs a YOLO11n-shaped network on one onnxruntime thread; held-out mAP",
    )
    add_json_argument(p)
    p.add_argument(
        "--model",
        type=model_path,
        default=None,
        help="ONNX model, a file or a shipped model's name (default: vtwin)",
    )
    p.add_argument(
        "--int8",
        type=Path,
        default=None,
        help="its INT8 version, timed and scored beside it (default with our model: ours)",
    )
    p.add_argument("--frames", type=int, default=FRAMES, help="frames to time per model")
    p.add_argument(
        "--quick", action="store_true", help="a small held-out set and fewer frames (for tests)"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from vtwin.models import default_model, int8_model, resolve_model

    model = args.model or default_model()
    int8 = args.int8 or (int8_model() if args.model is None and int8_model().is_file() else None)
    beside: dict[str, Path] = {} if int8 is None else {"int8": int8}
    if args.model is None:  # ours: the lite detector beside it, float and INT8
        for key, name in (("lite", "vtwin-lite"), ("lite_int8", "vtwin-lite-int8")):
            path = resolve_model(name)
            if path is not None and path.is_file():
                beside[key] = path
    result = measure(model, frames=args.frames, quick=args.quick, beside=beside)
    print_result(result, args.json)
    return 0
