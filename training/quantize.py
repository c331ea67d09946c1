"""``vtwin train quantize``: the committed detector as INT8, with onnxruntime's own tools.

Static quantization calibrated on twin renders of the *training* networks and scenes (never
the held-out ones): ``quant_pre_process`` (shape inference and graph optimisation), then
``quantize_static`` with per-channel INT8 weights and UINT8 activations (MinMax calibration)
on the network's body: its convolutions and what lies between them (ReLU, residual adds, the
pyramid's upsampling and concatenations), so that activations stay INT8 from the first
convolution to the heads (ReLU folds into the convolution before it). Quantizing the
convolutions alone left a dequantize-requantize pair around every ReLU, add and
concatenation: 8-16% of a frame, at the same mAP. The decode tail (everything after the heads'
last convolutions: softplus box distances, sigmoid scores and their concatenation into one
output) stays in float: quantizing it with one scale for pixel coordinates and scores
together halves mAP. Both formats are made, QDQ and QOperator; each
is timed on one thread beside the float model in the same run and scored on the held-out
renders, and the faster one whose mAP@0.5 is within ``--max-map-loss`` of the float model's
is written (with a JSON card of every figure). Needs ``onnx`` (the ``train`` or ``test``
extra).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from vtwin.common.detection import Detector, DetectorConfig
from vtwin.common.jsonio import dumps
from vtwin.training.dataset import HELD_OUT, TRAINING, DatasetSpec, DetectionSet, build_dataset

__all__ = ["CALIBRATION", "add_parser", "quantize_detector", "run", "time_detectors"]

# One scene per training network, the same scene seeds as training: renders the float model
# was trained on, never the held-out networks or seeds.
CALIBRATION = dataclasses.replace(TRAINING, scenes_per_site=1)
CALIBRATION_IMAGES = 128
MAX_MAP_LOSS = 0.01
FORMATS = ("qdq", "qoperator")
BODY_OPS = ["Conv", "Relu", "Add", "Resize", "Concat"]


def decode_tail(model: Any) -> list[str]:
    """Names of the nodes of an ONNX ``model`` that take the heads' outputs further (the
    decode tail): every node downstream of a ``Conv`` that no other ``Conv`` follows."""
    graph = model.graph
    users: dict[str, list[Any]] = {}
    for n in graph.node:
        for i in n.input:
            users.setdefault(i, []).append(n)

    def downstream(names: list[str]) -> set[str]:
        seen: set[str] = set()
        todo = list(names)
        while todo:
            for n in users.get(todo.pop(), []):
                if n.name not in seen:
                    seen.add(n.name)
                    todo.extend(n.output)
        return seen

    convs = [n for n in graph.node if n.op_type == "Conv"]
    by_name = {n.name: n for n in graph.node}
    heads = [
        c
        for c in convs
        if not any(by_name[m].op_type == "Conv" for m in downstream(list(c.output)))
    ]
    return sorted(downstream([o for c in heads for o in c.output]))


def _batches(det: Detector, images: np.ndarray) -> Iterator[dict[str, np.ndarray]]:
    for im in images:
        x, _ = det.preprocess(im)  # letterboxed renders: the letterbox is the identity
        yield {det.input_name: x}


def quantize_detector(
    model: Path, out: Path, calibration: DetectionSet, fmt: str, images: int = CALIBRATION_IMAGES
) -> Path:
    """Write ``model`` quantized to INT8 in format ``fmt`` (``qdq`` or ``qoperator``) at
    ``out``, calibrated on ``images`` frames of ``calibration``; its metadata is kept."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: one of {', '.join(FORMATS)}")
    det = Detector(model)
    pick = np.linspace(0, len(calibration.images) - 1, min(images, len(calibration.images)))
    frames = calibration.images[pick.astype(int)]

    class Reader(CalibrationDataReader):  # type: ignore[misc]
        def __init__(self) -> None:
            self.it = _batches(det, frames)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.it, None)

    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(model), str(pre), skip_symbolic_shape=True)
        quantize_static(
            str(pre),
            str(out),
            Reader(),
            quant_format=QuantFormat.QDQ if fmt == "qdq" else QuantFormat.QOperator,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
            calibrate_method=CalibrationMethod.MinMax,
            op_types_to_quantize=BODY_OPS,
            nodes_to_exclude=decode_tail(onnx.load(str(pre))),
        )
    # quantize_static drops the model's metadata (class names, channel order): put it back.
    src, q = onnx.load(str(model)), onnx.load(str(out))
    kept = {p.key for p in q.metadata_props}
    for prop in src.metadata_props:
        if prop.key not in kept:
            q.metadata_props.add(key=prop.key, value=prop.value)
    q.metadata_props.add(key="quantization", value=f"int8 static {fmt}, network body")
    onnx.save(q, str(out))
    return out


def time_detectors(
    models: dict[str, Path], frames: list[np.ndarray], n: int, rounds: int = 3
) -> dict[str, float]:
    """Milliseconds per frame (letterbox + inference + decode, one thread) of each model,
    interleaved in ``rounds`` so that a slower moment of the machine hits all alike; medians."""
    dets = {k: Detector(p, DetectorConfig(threads=1)) for k, p in models.items()}
    for d in dets.values():
        for f in frames[:3]:
            d(f)
    times: dict[str, list[float]] = {k: [] for k in dets}
    for _ in range(rounds):
        for k, d in dets.items():
            t0 = time.perf_counter()
            for i in range(n):
                d(frames[i % len(frames)])
            times[k].append((time.perf_counter() - t0) / n * 1e3)
    return {k: float(np.median(v)) for k, v in times.items()}


def run_quantize(
    model: Path,
    out: Path,
    cache: Path,
    calibration: DatasetSpec = CALIBRATION,
    held_out: DatasetSpec = HELD_OUT,
    images: int = CALIBRATION_IMAGES,
    frames: int = 100,
    max_map_loss: float = MAX_MAP_LOSS,
    progress: bool = True,
) -> dict[str, Any]:
    """Both formats made, timed and scored; the chosen one written to ``out`` with its card.
    The ``calibration`` renders are letterboxed to the model's own input, as it sees frames."""
    from vtwin.training.heldout import score_detector

    det = Detector(model)
    calibration = dataclasses.replace(calibration, input_hw=(det.height, det.width))
    cal = build_dataset(calibration, cache, progress=progress)
    held = build_dataset(held_out, cache, progress=progress)
    with tempfile.TemporaryDirectory() as tmp:
        made = {
            f: quantize_detector(model, Path(tmp) / f"{f}.onnx", cal, f, images) for f in FORMATS
        }
        frames_ = [held.images[k] for k in np.linspace(0, len(held.images) - 1, 10).astype(int)]
        ms = time_detectors({"float": model, **made}, frames_, frames)
        scores = {k: score_detector(p, held) for k, p in {"float": model, **made}.items()}
        ok = [f for f in FORMATS if scores["float"]["map50"] - scores[f]["map50"] <= max_map_loss]
        if not ok:
            raise RuntimeError(
                f"no INT8 format keeps mAP@0.5 within {max_map_loss} of the float model: "
                + ", ".join(f"{k} {v['map50']:.4f}" for k, v in scores.items())
            )
        best = min(ok, key=lambda f: ms[f])
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(made[best].read_bytes())
    card = {
        "model": out.name,
        "from": model.name,
        "format": best,
        "ops": BODY_OPS,
        "weights": "int8 per channel",
        "activations": "uint8 per tensor, MinMax",
        "calibration": {
            "images": min(images, len(cal.images)),
            "spec": {**dataclasses.asdict(calibration), "key": calibration.key()},
        },
        "held_out_spec_key": held_out.key(),
        "size_bytes": out.stat().st_size,
        "ms_per_frame_1thread": {k: round(v, 2) for k, v in ms.items()},
        "speedup_vs_float": {f: round(ms["float"] / ms[f], 2) for f in FORMATS},
        "map50": {k: v["map50"] for k, v in scores.items()},
        "map50_95": {k: v["map50_95"] for k, v in scores.items()},
        "recall": {k: v["recall"] for k, v in scores.items()},
    }
    out.with_suffix(".json").write_text(dumps(card, indent=2) + "\n")
    return card


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "quantize",
        help="the committed detector as INT8 (onnxruntime static quantization, calibrated on "
        "training renders), both formats timed and scored, the faster accurate one written",
    )
    p.add_argument(
        "--model",
        default=None,
        help="float ONNX model: a file, or vtwin / vtwin-lite for a shipped one (default: vtwin)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="INT8 model to write (default for a shipped model: its committed INT8 version)",
    )
    p.add_argument("--images", type=int, default=CALIBRATION_IMAGES, help="calibration frames")
    p.add_argument("--frames", type=int, default=100, help="frames timed per model and round")
    p.add_argument(
        "--max-map-loss", type=float, default=MAX_MAP_LOSS, help="held-out mAP@0.5 it may lose"
    )
    p.add_argument(
        "--cache", type=Path, default=None, help="rendered data cache (~/.cache/vtwin/detector)"
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="small calibration and held-out sets (for tests; not for the committed model)",
    )
    p.set_defaults(run=run)


QUICK_CALIBRATION = dataclasses.replace(TRAINING, sites=(("grid", 1),), scenes_per_site=1)
QUICK_HELD_OUT = dataclasses.replace(HELD_OUT, sites=(("rand", 7),), scenes_per_site=2)


def run(args: argparse.Namespace) -> int:
    from vtwin.models import DETECTOR, INT8, LITE, LITE_INT8, default_model, resolve_model

    cache = args.cache or Path.home() / ".cache" / "vtwin" / "detector"
    model = resolve_model(args.model) or Path(args.model) if args.model else default_model()
    # The shipped models' INT8 versions sit beside them; any other model needs --out.
    beside = {DETECTOR: INT8, LITE: LITE_INT8}.get(model.name)
    if args.out is not None:
        out = args.out
    elif beside is not None:
        out = model.with_name(beside)
    else:
        raise SystemExit(f"vtwin train quantize: give --out for the INT8 version of {model}")
    card = run_quantize(
        model,
        out,
        cache,
        calibration=QUICK_CALIBRATION if args.quick else CALIBRATION,
        held_out=QUICK_HELD_OUT if args.quick else HELD_OUT,
        images=args.images,
        frames=20 if args.quick else args.frames,
        max_map_loss=args.max_map_loss,
    )
    print(dumps(card))
    return 0
