"""A small anchor-free single-stage vehicle detector, its training loop and ONNX export.

Network: a plain conv backbone (strides 2..32, ReLU, BatchNorm folded at export) with a
top-down feature pyramid and one head per stride 8, 16 and 32. Each grid point predicts the
distances to the four box sides (in strides, softplus) and one score per class. Training
assigns a ground-truth box to the points near its centre on the level that suits its size
(FCOS-style centre sampling), regresses with GIoU and scores with a quality focal loss whose
target is the IoU of the predicted box, so a score says how well the box fits.

The export decodes in the graph and outputs ``[1, 4 + nc, N]`` (``cx, cy, w, h`` in input
pixels, then sigmoid class scores) exactly as an Ultralytics YOLO11 detect export does, so
:mod:`vtwin.common.detection` decodes both the same way.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from vtwin.common.progress import bar_disabled
from vtwin.training.dataset import DetectionSet

__all__ = ["TinyDetector", "TrainConfig", "assign_targets", "export_onnx", "train"]

STRIDES = (8, 16, 32)
# Largest box side (input pixels) handled by each level; the last takes everything bigger.
LEVEL_MAX = (56.0, 128.0, math.inf)
CENTRE_RADIUS = 2.5  # in strides


def _conv(c1: int, c2: int, k: int = 3, s: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c1, c2, k, s, k // 2, bias=False), nn.BatchNorm2d(c2), nn.ReLU(inplace=True)
    )


class _Residual(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = nn.Sequential(_conv(c, c), _conv(c, c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class TinyDetector(nn.Module):
    """Backbone, top-down pyramid and decoupled heads at strides 8, 16, 32."""

    def __init__(
        self,
        num_classes: int = 3,
        width: tuple[int, ...] = (16, 32, 48, 80, 128),
        neck: int = 64,
        lateral_k: int = 3,
    ):
        """``neck``: channels of the pyramid and heads; ``lateral_k``: kernel of the pyramid's
        lateral convolutions at strides 16 and 8 (the lite detector: 48 and 1)."""
        super().__init__()
        c1, c2, c3, c4, c5 = width
        self.num_classes = num_classes
        self.stem = nn.Sequential(_conv(3, c1, 3, 2), _conv(c1, c2, 3, 2))
        self.s8 = nn.Sequential(_conv(c2, c3, 3, 2), _Residual(c3))
        self.s16 = nn.Sequential(_conv(c3, c4, 3, 2), _Residual(c4))
        self.s32 = nn.Sequential(_conv(c4, c5, 3, 2), _Residual(c5))
        n = neck
        self.lat5 = _conv(c5, n, 1)
        self.lat4 = _conv(c4 + n, n, lateral_k)
        self.lat3 = _conv(c3 + n, n, lateral_k)
        self.heads = nn.ModuleList(
            nn.Sequential(_conv(n, n), nn.Conv2d(n, 4 + num_classes, 1)) for _ in STRIDES
        )
        for h in self.heads:
            last = h[-1]
            assert isinstance(last, nn.Conv2d) and last.bias is not None
            nn.init.constant_(last.bias[4:], -4.0)  # low initial scores: most points are empty
        self.decode_output = False

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        f8 = self.s8(self.stem(x))
        f16 = self.s16(f8)
        f32 = self.s32(f16)
        p5 = self.lat5(f32)
        p4 = self.lat4(torch.cat([F.interpolate(p5, size=f16.shape[2:], mode="nearest"), f16], 1))
        p3 = self.lat3(torch.cat([F.interpolate(p4, size=f8.shape[2:], mode="nearest"), f8], 1))
        return [h(p) for h, p in zip(self.heads, (p3, p4, p5), strict=True)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw ``[B, 4 + nc, N]`` (side distances in strides before softplus, logits), or the
        decoded YOLO layout when ``decode_output`` is set (export)."""
        outs = self.features(x)
        raw = torch.cat([o.flatten(2) for o in outs], 2)
        if not self.decode_output:
            return raw
        points, strides = grid_points([o.shape[2:] for o in outs], x.device)
        ltrb = F.softplus(raw[:, :4]) * strides[None, None, :]
        x1 = points[None, 0] - ltrb[:, 0]
        y1 = points[None, 1] - ltrb[:, 1]
        x2 = points[None, 0] + ltrb[:, 2]
        y2 = points[None, 1] + ltrb[:, 3]
        box = torch.stack([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1], 1)
        return torch.cat([box, torch.sigmoid(raw[:, 4:])], 1)


def grid_points(
    shapes: list[Any], device: torch.device | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres ``(2, N)`` of every grid point of every level (input pixels) and their strides."""
    pts, strides = [], []
    for (h, w), s in zip(shapes, STRIDES, strict=True):
        ys, xs = torch.meshgrid(
            torch.arange(int(h), device=device), torch.arange(int(w), device=device), indexing="ij"
        )
        pts.append(torch.stack([xs.flatten(), ys.flatten()]).float() * s + s / 2)
        strides.append(torch.full((int(h) * int(w),), float(s), device=device))
    return torch.cat(pts, 1), torch.cat(strides)


def level_shapes(height: int, width: int) -> list[tuple[int, int]]:
    """Grid sizes of the three levels for an input of ``height x width``."""
    out = []
    h, w = height, width
    for _ in range(5):
        h, w = (h + 1) // 2, (w + 1) // 2
        if len(out) < 3 and _ >= 2:
            out.append((h, w))
    return out


def assign_targets(
    boxes: np.ndarray,
    classes: np.ndarray,
    ignore: np.ndarray,
    points: np.ndarray,
    strides: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per grid point: the box it regresses (``(N, 4)``) and its class (-1 background,
    -2 ignored: inside a box that is too little visible to be a positive or a negative).

    Args:
        boxes: ``(M, 4)`` positive boxes; classes ``(M,)``; ignore ``(K, 4)`` ignore regions.
        points: ``(N, 2)`` grid centres; strides ``(N,)``.
    """
    n = len(points)
    target = np.zeros((n, 4), np.float32)
    label = np.full(n, -1, np.int64)
    px, py = points[:, 0], points[:, 1]
    for b in ignore:
        inside = (px > b[0]) & (px < b[2]) & (py > b[1]) & (py < b[3])
        label[inside] = -2
    if len(boxes) == 0:
        return target, label
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    best = np.full(n, np.inf)
    lo = np.array((0.0,) + LEVEL_MAX[:-1])
    hi = np.array(LEVEL_MAX)
    level_of_stride = {s: k for k, s in enumerate(STRIDES)}
    lvl = np.array([level_of_stride[int(s)] for s in strides]) if n else np.zeros(0, int)
    for j, b in enumerate(boxes):
        side = max(b[2] - b[0], b[3] - b[1])
        k = int(np.nonzero((side >= lo) & (side < hi))[0][0])
        on = lvl == k
        cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
        r = CENTRE_RADIUS * strides
        sel = on & (px > b[0]) & (px < b[2]) & (py > b[1]) & (py < b[3])
        sel &= (np.abs(px - cx) < r) & (np.abs(py - cy) < r)
        if not sel.any():  # a box smaller than a stride: its nearest point on its level
            d = np.where(on, (px - cx) ** 2 + (py - cy) ** 2, np.inf)
            sel = np.zeros(n, bool)
            sel[int(np.argmin(d))] = True
        take = sel & (area[j] < best)
        best[take] = area[j]
        target[take] = b
        label[take] = classes[j]
    return target, label


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters (the defaults made the committed model)."""

    steps: int = 3500
    batch: int = 16
    lr: float = 2e-3
    weight_decay: float = 5e-4
    seed: int = 0
    threads: int = 2
    min_visible: float = 0.3
    box_weight: float = 2.0
    neck: int = 64  # pyramid and head channels (TinyDetector)
    lateral_k: int = 3  # pyramid lateral kernel at strides 16 and 8


LITE = {"neck": 48, "lateral_k": 1}  # the lite detector's shape (``vtwin train detector --lite``)


def _augment(
    img: np.ndarray, boxes: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flip, zoom/shift, colour jitter. Returns image, boxes and a keep mask (boxes whose
    area mostly left the image come back with keep False, to be ignored)."""
    h, w = img.shape[:2]
    if rng.random() < 0.5:
        img = img[:, ::-1]
        boxes = boxes.copy()
        boxes[:, [0, 2]] = w - boxes[:, [2, 0]]
    s = float(rng.uniform(0.75, 1.5)) if rng.random() < 0.6 else 1.0
    tx = float(rng.uniform(-0.2, 0.2) * w) if s != 1.0 else 0.0
    ty = float(rng.uniform(-0.2, 0.2) * h) if s != 1.0 else 0.0
    keep = np.ones(len(boxes), bool)
    if s != 1.0:
        m = np.array([[s, 0, (1 - s) * w / 2 + tx], [0, s, (1 - s) * h / 2 + ty]], np.float32)
        img = cv2.warpAffine(
            np.ascontiguousarray(img),
            m,
            (w, h),
            borderValue=(114, 114, 114),
            flags=cv2.INTER_LINEAR,
        )
        b = boxes * s
        b[:, [0, 2]] += m[0, 2]
        b[:, [1, 3]] += m[1, 2]
        area0 = np.maximum((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]), 1e-6)
        b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
        b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
        area1 = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        keep = area1 / area0 >= 0.5
        boxes = b
    img = np.ascontiguousarray(img).astype(np.float32)
    gain = rng.uniform(0.7, 1.3, 3).astype(np.float32) * float(rng.uniform(0.6, 1.4))
    img = img * gain[None, None, :] + float(rng.normal(0, 8))
    if rng.random() < 0.3:
        img += rng.normal(0, rng.uniform(2, 8), img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8), boxes.astype(np.float32), keep


def _giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    lt = torch.max(a[:, :2], b[:, :2])
    rb = torch.min(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(1)
    union = area_a + area_b - inter + 1e-7
    iou = inter / union
    lt_c = torch.min(a[:, :2], b[:, :2])
    rb_c = torch.max(a[:, 2:], b[:, 2:])
    hull = (rb_c - lt_c).clamp(min=0).prod(1) + 1e-7
    return iou - (hull - union) / hull, iou


def _batch(
    data: DetectionSet,
    idx: np.ndarray,
    rng: np.random.Generator,
    points: np.ndarray,
    strides: np.ndarray,
    min_visible: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    imgs, targets, labels = [], [], []
    for k in idx:
        boxes, classes, vis = data.targets(int(k))
        img, boxes, keep = _augment(data.images[int(k)], boxes, rng)
        pos = keep & (vis >= min_visible)
        wh = np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
        pos &= wh >= 2.0
        t, lab = assign_targets(boxes[pos], classes[pos], boxes[~pos], points, strides)
        imgs.append(img[:, :, ::-1].transpose(2, 0, 1))
        targets.append(t)
        labels.append(lab)
    x = torch.from_numpy(np.ascontiguousarray(np.stack(imgs))).float() / 255.0
    return x, torch.from_numpy(np.stack(targets)), torch.from_numpy(np.stack(labels))


def _loss(
    model: TinyDetector,
    x: torch.Tensor,
    target: torch.Tensor,
    label: torch.Tensor,
    pts: torch.Tensor,
    strides: torch.Tensor,
    box_weight: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    raw = model(x)  # (B, 4 + nc, N)
    b, _, n = raw.shape
    nc = model.num_classes
    ltrb = F.softplus(raw[:, :4]) * strides[None, None, :]
    pred = torch.stack(
        [pts[0] - ltrb[:, 0], pts[1] - ltrb[:, 1], pts[0] + ltrb[:, 2], pts[1] + ltrb[:, 3]], 2
    )  # (B, N, 4)
    logits = raw[:, 4:].transpose(1, 2)  # (B, N, nc)
    pos = label >= 0
    n_pos = max(1.0, float(pos.sum()))
    cls_target = torch.zeros_like(logits)
    box_loss = torch.zeros((), dtype=raw.dtype)
    if pos.any():
        giou, iou = _giou(pred[pos], target[pos])
        box_loss = (1.0 - giou).sum() / n_pos
        lab = label[pos]
        q = iou.detach().clamp(min=0.05)
        cls_target[pos] = F.one_hot(lab, nc).to(raw.dtype) * q[:, None]
    weight = (label != -2).to(raw.dtype)[..., None]
    p = torch.sigmoid(logits)
    qfl = F.binary_cross_entropy_with_logits(logits, cls_target, reduction="none")
    qfl = (qfl * (p - cls_target).abs().pow(2) * weight).sum() / n_pos
    total = qfl + box_weight * box_loss
    return total, {"cls": float(qfl.detach()), "box": float(box_loss.detach()), "pos": n_pos / b}


def train(
    data: DetectionSet,
    config: TrainConfig,
    progress: bool = True,
    log: list[dict[str, float]] | None = None,
) -> TinyDetector:
    """Train a detector on ``data``; deterministic for a seed and thread count."""
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng(config.seed)
    model = TinyDetector(num_classes=3, neck=config.neck, lateral_k=config.lateral_k)
    h, w = data.images.shape[1:3]
    pts, strides = grid_points(level_shapes(h, w))
    pts_np, strides_np = pts.T.numpy(), strides.numpy()
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    warm = min(200, config.steps // 10)

    def lr_at(step: int) -> float:
        if step < warm:
            return config.lr * (step + 1) / warm
        frac = (step - warm) / max(1, config.steps - warm)
        return config.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))

    model.train()
    n = len(data.images)
    order = rng.permutation(n)
    at = 0
    bar = tqdm(range(config.steps), desc="train detector", disable=bar_disabled(progress))
    t0 = time.perf_counter()
    ema: float | None = None
    for step in bar:
        if at + config.batch > n:
            order, at = rng.permutation(n), 0
        idx = order[at : at + config.batch]
        at += config.batch
        x, target, label = _batch(data, idx, rng, pts_np, strides_np, config.min_visible)
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        loss, parts = _loss(model, x, target, label, pts, strides, config.box_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        value = float(loss.detach())
        ema = value if ema is None else 0.98 * ema + 0.02 * value
        bar.set_postfix(loss=f"{ema:.3f}", cls=f"{parts['cls']:.3f}", box=f"{parts['box']:.3f}")
        if log is not None and (step % 50 == 0 or step == config.steps - 1):
            log.append({"step": step, "loss": ema, **parts, "s": time.perf_counter() - t0})
    model.eval()
    return model


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def export_onnx(
    model: TinyDetector,
    file: Path,
    height: int,
    width: int,
    names: tuple[str, ...] = ("car", "van", "bus"),
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Write ``model`` as ONNX with the YOLO detect output layout and class names metadata."""
    import onnx

    model = model.eval()
    model.decode_output = True
    file.parent.mkdir(parents=True, exist_ok=True)
    x = torch.zeros(1, 3, height, width)
    try:
        with warnings.catch_warnings():
            # Grid sizes become constants of the graph: intended, the input size is fixed.
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            torch.onnx.export(
                model,
                (x,),
                str(file),
                input_names=["images"],
                output_names=["output0"],
                opset_version=17,
                dynamo=False,
            )
    finally:
        model.decode_output = False
    m = onnx.load(str(file))
    meta = {
        "names": repr(dict(enumerate(names))),
        "imgsz": repr([height, width]),
        "task": "detect",
        "stride": "32",
        "author": "vtwin",
        **{k: str(v) for k, v in (metadata or {}).items()},
    }
    del m.metadata_props[:]
    for k, v in meta.items():
        entry = m.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(m, str(file))
    return file
