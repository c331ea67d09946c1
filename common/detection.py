"""Vehicle detection with an ONNX model: letterbox, run, decode YOLO output, NMS.

One decoder serves our committed model and a user's own Ultralytics YOLO11/YOLOv8 detect
export: both output ``[1, 4 + nc, N]`` with ``cx, cy, w, h`` in input pixels followed by one
score per class. The input size and the class count are read from the model.

Input size, class count, class names and, where the model's metadata says so, the channel
order (``channel_order``: ``rgb``, the default, or ``bgr``) and the pixel scale (``input_scale``,
default ``1/255``) are read from the model, so a COCO model converted from another framework
runs as it is (its 80 classes are cut to COCO's road vehicles).

The pure parts (:func:`letterbox`, :func:`decode`, :func:`nms`) need only numpy and OpenCV;
:class:`Detector` holds the onnxruntime session.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "COCO_VEHICLE_CLASSES",
    "Detections",
    "Detector",
    "DetectorConfig",
    "DetectorError",
    "Letterbox",
    "decode",
    "letterbox",
    "nms",
]

FloatArray = NDArray[np.float32]
Image = NDArray[np.uint8]

# COCO class indices of road vehicles in a stock YOLO export, and the names we give them.
COCO_VEHICLE_CLASSES = {2: "car", 3: "motorcycle", 5: "bus", 7: "truck"}
TWIN_CLASSES = ("car", "van", "bus")
PAD_VALUE = 114


class DetectorError(ValueError):
    """A model file that cannot be used, with the file and what was expected."""


@dataclass(frozen=True)
class Detections:
    """Boxes of one frame as a struct of arrays, in source-image pixels."""

    boxes: FloatArray  # (M, 4) x1, y1, x2, y2
    scores: FloatArray  # (M,)
    classes: NDArray[np.int32]  # (M,) model class index
    names: tuple[str, ...] = ()  # the model's class names, by index

    def __len__(self) -> int:
        return len(self.scores)

    def class_names(self) -> dict[int, str] | None:
        """The name of each class index these boxes have, as a detections message carries
        them (None where the model names no classes)."""
        if not self.names:
            return None
        return {int(c): self.names[int(c)] for c in np.unique(self.classes) if c < len(self.names)}

    def rows(self) -> NDArray[np.float64]:
        """``(M, 6)`` rows ``x1, y1, x2, y2, score, class``, as a detections message holds them."""
        return np.column_stack([self.boxes, self.scores, self.classes]).astype(np.float64)


@dataclass(frozen=True)
class Letterbox:
    """How a source image was fitted into the model input: ``input = source * scale + pad``."""

    scale: float
    pad_x: float
    pad_y: float

    def to_source(self, boxes: FloatArray, width: int, height: int) -> FloatArray:
        """Boxes ``x1, y1, x2, y2`` in input pixels, back in source pixels (clipped)."""
        out = boxes.copy()
        out[:, [0, 2]] = (out[:, [0, 2]] - self.pad_x) / self.scale
        out[:, [1, 3]] = (out[:, [1, 3]] - self.pad_y) / self.scale
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, width)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, height)
        return out


def letterbox(image: Image, height: int, width: int) -> tuple[Image, Letterbox]:
    """Fit ``image`` (H, W, 3) into ``height x width`` keeping its aspect, centred, grey padded."""
    h, w = image.shape[:2]
    scale = min(height / h, width / w)
    nh, nw = int(round(h * scale)), int(round(w * scale))
    out = np.full((height, width, 3), PAD_VALUE, dtype=np.uint8)
    py, px = (height - nh) // 2, (width - nw) // 2
    if (nh, nw) == (h, w):
        out[py : py + nh, px : px + nw] = image
    elif scale < 0.5:
        # Area averaging at a non-integer ratio costs ~4 ms for 720p; bilinear to twice the
        # size and then an exact 2:1 area step gives the same image to 0.3 grey levels in ~1 ms.
        mid = cv2.resize(image, (2 * nw, 2 * nh), interpolation=cv2.INTER_LINEAR)
        out[py : py + nh, px : px + nw] = cv2.resize(mid, (nw, nh), interpolation=cv2.INTER_AREA)
    elif 0.5 < scale < 1.0:
        # A sub-stream (640x360 into 416 wide): area averaging at this ratio costs ~1.6 ms,
        # bilinear 0.23 ms, and our detector scores the same on either (mAP@0.5 0.835 vs 0.836).
        out[py : py + nh, px : px + nw] = cv2.resize(
            image, (nw, nh), interpolation=cv2.INTER_LINEAR
        )
    else:
        out[py : py + nh, px : px + nw] = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out, Letterbox(scale, float(px), float(py))


def nms(boxes: FloatArray, scores: FloatArray, iou: float) -> NDArray[np.int64]:
    """Indices of the boxes kept by greedy non-maximum suppression, best first."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    x1, y1, x2, y2 = boxes.T
    area = np.maximum(x2 - x1, 0) * np.maximum(y2 - y1, 0)
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while len(order):
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        iw = np.maximum(0.0, np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]))
        ih = np.maximum(0.0, np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]))
        inter = iw * ih
        union = area[i] + area[rest] - inter
        overlap = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
        order = rest[overlap <= iou]
    return np.asarray(keep, dtype=np.int64)


def decode(
    output: NDArray[Any],
    score_threshold: float,
    iou_threshold: float,
    classes: Sequence[int] | None = None,
    max_detections: int = 300,
    class_agnostic: bool = True,
) -> tuple[FloatArray, FloatArray, NDArray[np.int32]]:
    """Boxes ``x1, y1, x2, y2`` (input pixels), scores and classes from a ``[1, 4+nc, N]`` output.

    Args:
        classes: class indices to keep (others are ignored before NMS); None keeps all.
        class_agnostic: one NMS over all classes (a van and a car cannot share a box), else
            per class.
    """
    if output.ndim != 3 or output.shape[0] != 1 or output.shape[1] < 5:
        raise ValueError(f"expected an output of shape [1, 4 + nc, N], got {list(output.shape)}")
    pred = np.asarray(output[0], dtype=np.float32)
    cls_scores = pred[4:]
    if classes is not None:
        mask = np.full(cls_scores.shape[0], -np.inf, dtype=np.float32)
        mask[[c for c in classes if 0 <= c < cls_scores.shape[0]]] = 0.0
        cls_scores = cls_scores + mask[:, None]
    cls = np.argmax(cls_scores, axis=0)
    score = cls_scores[cls, np.arange(cls_scores.shape[1])]
    sel = np.nonzero(score >= score_threshold)[0]
    if len(sel) == 0:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32)
    cx, cy, w, h = pred[:4, sel]
    boxes = np.column_stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]).astype(np.float32)
    score, cls = score[sel], cls[sel].astype(np.int32)
    if class_agnostic:
        keep = nms(boxes, score, iou_threshold)
    else:
        # Offset each class far apart so one NMS pass never suppresses across classes.
        off = (cls.astype(np.float32) * (float(boxes.max()) + 1.0))[:, None]
        keep = nms(boxes + off, score, iou_threshold)
    keep = keep[:max_detections]
    return boxes[keep], score[keep], cls[keep]


@dataclass(frozen=True)
class DetectorConfig:
    """How a detector runs: thresholds, classes to keep and onnxruntime threads."""

    score_threshold: float = 0.35
    iou_threshold: float = 0.5
    threads: int = 1
    classes: tuple[int, ...] | None = None  # None: all of ours, or COCO's vehicles for 80 classes
    class_agnostic: bool = True
    max_detections: int = 300
    providers: tuple[str, ...] = field(default=("CPUExecutionProvider",))


class Detector:
    """An onnxruntime session over a YOLO-layout detect model."""

    def __init__(self, model: str | Path, config: DetectorConfig | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(model)
        self.config = config or DetectorConfig()
        if not self.path.is_file():
            raise DetectorError(f"{self.path}: model file not found")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, self.config.threads)
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(
                str(self.path), sess_options=opts, providers=list(self.config.providers)
            )
        except Exception as e:  # onnxruntime raises its own exception types
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise DetectorError(f"{self.path}: not a usable ONNX model ({first})") from None
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise DetectorError(
                f"{self.path}: expected one image input [1, 3, H, W], "
                f"got {[(i.name, i.shape) for i in inputs]}"
            )
        shape = inputs[0].shape
        if not all(isinstance(d, int) for d in shape[2:]) or shape[1] not in (3, "3"):
            raise DetectorError(
                f"{self.path}: expected a fixed-size input [1, 3, H, W], got {shape}"
            )
        # A batch axis left free at export (a name, not 1) takes several frames in one run.
        self.batches = not isinstance(shape[0], int)
        self.input_name = inputs[0].name
        self.height, self.width = int(shape[2]), int(shape[3])
        oshape = outputs[0].shape
        if len(oshape) != 3 or not isinstance(oshape[1], int) or oshape[1] < 5:
            raise DetectorError(
                f"{self.path}: expected a YOLO detect output [1, 4 + nc, N], got {oshape}"
            )
        self.num_classes = int(oshape[1]) - 4
        meta = self.session.get_modelmeta().custom_metadata_map
        names = _class_names(meta, self.num_classes)
        self.class_names = names
        order = meta.get("channel_order", "rgb").strip().lower()
        if order not in ("rgb", "bgr"):
            raise DetectorError(
                f"{self.path}: metadata channel_order must be rgb or bgr: {order!r}"
            )
        self.channel_order = order
        try:
            self.input_scale = float(meta.get("input_scale", 1.0 / 255.0))
        except ValueError:
            raise DetectorError(
                f"{self.path}: metadata input_scale is not a number: {meta['input_scale']!r}"
            ) from None
        if self.config.classes is not None:
            self.keep_classes: tuple[int, ...] | None = self.config.classes
        elif self.num_classes == 80:
            self.keep_classes = tuple(COCO_VEHICLE_CLASSES)
        else:
            self.keep_classes = None

    def preprocess(self, image: Image) -> tuple[NDArray[np.float32], Letterbox]:
        """BGR uint8 image to the model's NCHW float input (RGB unless the model says BGR,
        scaled by its ``input_scale``) and its letterbox."""
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected a BGR image (H, W, 3), got shape {image.shape}")
        boxed, lb = letterbox(image, self.height, self.width)
        x = np.empty((1, 3, self.height, self.width), dtype=np.float32)
        bgr = self.channel_order == "bgr"
        for c in range(3):  # BGR -> RGB planes (or kept BGR), scaled
            src = boxed[:, :, c if bgr else 2 - c]
            np.multiply(src, self.input_scale, out=x[0, c], casting="unsafe")
        return x, lb

    def raw(self, image: Image) -> tuple[NDArray[np.float32], Letterbox]:
        """The model's raw output for one frame, and the letterbox used."""
        x, lb = self.preprocess(image)
        out = self.session.run(None, {self.input_name: x})[0]
        return np.asarray(out, dtype=np.float32), lb

    def __call__(self, image: Image) -> Detections:
        out, lb = self.raw(image)
        return self._detections(out, lb, image)

    def detect_many(self, images: Sequence[Image]) -> list[Detections]:
        """Several frames (of one camera or several): one run of the model for all where its
        batch axis is free (:attr:`batches`), else one run each; the same detections either
        way."""
        if not self.batches or len(images) < 2:
            return [self(im) for im in images]
        prepared = [self.preprocess(im) for im in images]
        x = np.concatenate([p[0] for p in prepared])
        out = np.asarray(self.session.run(None, {self.input_name: x})[0], dtype=np.float32)
        return [
            self._detections(out[k : k + 1], lb, im)
            for k, ((_, lb), im) in enumerate(zip(prepared, images, strict=True))
        ]

    def _detections(self, out: NDArray[np.float32], lb: Letterbox, image: Image) -> Detections:
        c = self.config
        boxes, scores, classes = decode(
            out,
            c.score_threshold,
            c.iou_threshold,
            self.keep_classes,
            c.max_detections,
            c.class_agnostic,
        )
        h, w = image.shape[:2]
        return Detections(lb.to_source(boxes, w, h), scores, classes, self.class_names)


def _class_names(meta: dict[str, str], nc: int) -> tuple[str, ...]:
    """Class names from the model's metadata (Ultralytics writes ``names`` as a dict literal)."""
    text = meta.get("names", "")
    names: dict[int, str] = {}
    if text:
        import ast

        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = None
        if isinstance(value, dict):
            names = {int(k): str(v) for k, v in value.items()}
        elif isinstance(value, list | tuple):
            names = dict(enumerate(str(v) for v in value))
    if not names and nc == 80:
        names = dict(COCO_VEHICLE_CLASSES)
    if not names and nc == len(TWIN_CLASSES):
        names = dict(enumerate(TWIN_CLASSES))
    return tuple(names.get(k, str(k)) for k in range(nc))
