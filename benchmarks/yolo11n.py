"""A YOLO11n-shaped detect network as an ONNX graph with random weights, for speed comparisons.

Built with ``onnx.helper`` (no torch): the layer list, channel widths and head of Ultralytics'
``yolo11n.yaml`` at scale ``n`` (depth 0.5, width 0.25): Conv / C3k2 / SPPF / C2PSA backbone,
the PAN neck and the decoupled Detect head with DFL, decoded to ``[1, 4 + nc, N]``. BatchNorm is
folded into the convolutions as an export would do. Random weights: speed only, not accuracy.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["build_yolo11n"]


class _Graph:
    def __init__(self, seed: int) -> None:
        from onnx import helper

        self.h = helper
        self.nodes: list[Any] = []
        self.inits: list[Any] = []
        self.rng = np.random.default_rng(seed)
        self.k = 0

    def name(self, p: str) -> str:
        self.k += 1
        return f"{p}{self.k}"

    def const(self, arr: np.ndarray, p: str = "c") -> str:
        from onnx import numpy_helper

        n = self.name(p)
        self.inits.append(numpy_helper.from_array(arr, n))
        return n

    def op(self, op: str, inputs: list[str], **attrs: Any) -> str:
        out = self.name(op.lower())
        self.nodes.append(self.h.make_node(op, inputs, [out], **attrs))
        return out

    def ops(self, op: str, inputs: list[str], n: int, **attrs: Any) -> list[str]:
        outs = [self.name(op.lower()) for _ in range(n)]
        self.nodes.append(self.h.make_node(op, inputs, outs, **attrs))
        return outs

    def conv(
        self, x: str, c1: int, c2: int, k: int = 1, s: int = 1, g: int = 1, act: bool = True
    ) -> str:
        w = (self.rng.standard_normal((c2, c1 // g, k, k)) * (2.0 / (c1 * k * k)) ** 0.5).astype(
            np.float32
        )
        b = np.zeros(c2, np.float32)
        y = self.op(
            "Conv",
            [x, self.const(w, "w"), self.const(b, "b")],
            kernel_shape=[k, k],
            strides=[s, s],
            pads=[k // 2] * 4,
            group=g,
        )
        return self.op("Mul", [y, self.op("Sigmoid", [y])]) if act else y

    def split(self, x: str, sizes: list[int], axis: int = 1) -> list[str]:
        return self.ops("Split", [x, self.const(np.array(sizes, np.int64))], len(sizes), axis=axis)

    def cat(self, xs: list[str], axis: int = 1) -> str:
        return self.op("Concat", xs, axis=axis)

    # ---- Ultralytics blocks ---------------------------------------------------------------------

    def bottleneck(self, x: str, c1: int, c2: int, shortcut: bool, e: float = 0.5) -> str:
        c_ = int(c2 * e)
        y = self.conv(self.conv(x, c1, c_, 3), c_, c2, 3)
        return self.op("Add", [x, y]) if shortcut and c1 == c2 else y

    def c3k(self, x: str, c1: int, c2: int, n: int = 2, shortcut: bool = True) -> str:
        c_ = int(c2 * 0.5)
        a = self.conv(x, c1, c_, 1)
        for _ in range(n):
            a = self.bottleneck(a, c_, c_, shortcut, e=1.0)
        b = self.conv(x, c1, c_, 1)
        return self.conv(self.cat([a, b]), 2 * c_, c2, 1)

    def c3k2(self, x: str, c1: int, c2: int, n: int, c3k: bool, e: float = 0.5) -> str:
        c = int(c2 * e)
        y = self.split(self.conv(x, c1, 2 * c, 1), [c, c])
        for _ in range(n):
            y.append(self.c3k(y[-1], c, c, 2) if c3k else self.bottleneck(y[-1], c, c, True))
        return self.conv(self.cat(y), (2 + n) * c, c2, 1)

    def sppf(self, x: str, c1: int, c2: int, k: int = 5) -> str:
        c_ = c1 // 2
        y = [self.conv(x, c1, c_, 1)]
        for _ in range(3):
            y.append(
                self.op("MaxPool", [y[-1]], kernel_shape=[k, k], strides=[1, 1], pads=[k // 2] * 4)
            )
        return self.conv(self.cat(y), 4 * c_, c2, 1)

    def c2psa(self, x: str, c1: int, hw: tuple[int, int]) -> str:
        c = c1 // 2
        a, b = self.split(self.conv(x, c1, 2 * c, 1), [c, c])
        heads = max(1, c // 64)
        head_dim = c // heads
        key_dim = head_dim // 2
        n = hw[0] * hw[1]
        qkv = self.conv(b, c, c + 2 * key_dim * heads, 1, act=False)
        qkv = self.op(
            "Reshape", [qkv, self.const(np.array([1, heads, 2 * key_dim + head_dim, n], np.int64))]
        )
        q, k, v = self.split(qkv, [key_dim, key_dim, head_dim], axis=2)
        att = self.op("MatMul", [self.op("Transpose", [q], perm=[0, 1, 3, 2]), k])
        att = self.op("Mul", [att, self.const(np.array(key_dim**-0.5, np.float32))])
        att = self.op("Softmax", [att], axis=-1)
        y = self.op("MatMul", [v, self.op("Transpose", [att], perm=[0, 1, 3, 2])])
        shape = self.const(np.array([1, c, hw[0], hw[1]], np.int64))
        y = self.op("Reshape", [y, shape])
        pe = self.conv(self.op("Reshape", [v, shape]), c, c, 3, g=c, act=False)
        y = self.conv(self.op("Add", [y, pe]), c, c, 1, act=False)
        b = self.op("Add", [b, y])
        f = self.conv(self.conv(b, c, 2 * c, 1), 2 * c, c, 1, act=False)
        b = self.op("Add", [b, f])
        return self.conv(self.cat([a, b]), 2 * c, c1, 1)

    def up(self, x: str) -> str:
        return self.op(
            "Resize", [x, "", self.const(np.array([1, 1, 2, 2], np.float32))], mode="nearest"
        )


def build_yolo11n(
    file: Path, height: int, width: int, num_classes: int = 80, seed: int = 0
) -> Path:
    """Write a YOLO11n-shaped detect model for ``height x width`` input to ``file``."""
    from onnx import TensorProto, checker, helper, save

    g = _Graph(seed)
    x = "images"
    h8, w8 = -(-height // 8), -(-width // 8)
    h16, w16 = -(-h8 // 2), -(-w8 // 2)
    h32, w32 = -(-h16 // 2), -(-w16 // 2)
    y = g.conv(x, 3, 16, 3, 2)
    y = g.conv(y, 16, 32, 3, 2)
    y = g.c3k2(y, 32, 64, 1, False, 0.25)
    y = g.conv(y, 64, 64, 3, 2)
    p3 = g.c3k2(y, 64, 128, 1, False, 0.25)
    y = g.conv(p3, 128, 128, 3, 2)
    p4 = g.c3k2(y, 128, 128, 1, True)
    y = g.conv(p4, 128, 256, 3, 2)
    y = g.c3k2(y, 256, 256, 1, True)
    y = g.sppf(y, 256, 256)
    p5 = g.c2psa(y, 256, (h32, w32))
    n13 = g.c3k2(g.cat([g.up(p5), p4]), 384, 128, 1, False)
    o3 = g.c3k2(g.cat([g.up(n13), p3]), 256, 64, 1, False)
    o4 = g.c3k2(g.cat([g.conv(o3, 64, 64, 3, 2), n13]), 192, 128, 1, False)
    o5 = g.c3k2(g.cat([g.conv(o4, 128, 128, 3, 2), p5]), 384, 256, 1, True)
    c2, c3 = max(16, 64 // 4, 64), max(64, min(num_classes, 100))
    outs = []
    for feat, ch in ((o3, 64), (o4, 128), (o5, 256)):
        box = g.conv(g.conv(g.conv(feat, ch, c2, 3), c2, c2, 3), c2, 64, 1, act=False)
        cls = g.conv(g.conv(feat, ch, ch, 3, g=ch), ch, c3, 1)
        cls = g.conv(g.conv(cls, c3, c3, 3, g=c3), c3, c3, 1)
        cls = g.conv(cls, c3, num_classes, 1, act=False)
        outs.append(
            g.op(
                "Reshape",
                [g.cat([box, cls]), g.const(np.array([1, 64 + num_classes, -1], np.int64))],
            )
        )
    raw = g.cat(outs, axis=2)
    box, cls = g.split(raw, [64, num_classes])
    # DFL: softmax over 16 bins per side, expectation by a 1x1 "conv" of 0..15.
    n_pts = h8 * w8 + h16 * w16 + h32 * w32
    d = g.op("Reshape", [box, g.const(np.array([1, 4, 16, n_pts], np.int64))])
    d = g.op("Softmax", [d], axis=2)
    d = g.op(
        "ReduceSum",
        [
            g.op("Mul", [d, g.const(np.arange(16, dtype=np.float32).reshape(1, 1, 16, 1))]),
            g.const(np.array([2], np.int64)),
        ],
        keepdims=0,
    )
    lt, rb = g.split(d, [2, 2])
    anchors, strides = [], []
    for (hh, ww), s in (((h8, w8), 8), ((h16, w16), 16), ((h32, w32), 32)):
        ys, xs = np.meshgrid(np.arange(hh) + 0.5, np.arange(ww) + 0.5, indexing="ij")
        anchors.append(np.stack([xs.ravel(), ys.ravel()]))
        strides.append(np.full(hh * ww, s, np.float32))
    anc = g.const(np.concatenate(anchors, 1)[None].astype(np.float32))
    st = g.const(np.concatenate(strides)[None, None])
    x1y1 = g.op("Sub", [anc, lt])
    x2y2 = g.op("Add", [anc, rb])
    cxy = g.op("Div", [g.op("Add", [x1y1, x2y2]), g.const(np.array(2.0, np.float32))])
    wh = g.op("Sub", [x2y2, x1y1])
    boxes = g.op("Mul", [g.cat([cxy, wh]), st])
    out = g.cat([boxes, g.op("Sigmoid", [cls])])
    g.nodes.append(helper.make_node("Identity", [out], ["output0"]))
    graph = helper.make_graph(
        g.nodes,
        "yolo11n_shaped",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, height, width])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 4 + num_classes, n_pts])],
        g.inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    checker.check_model(model)
    file.parent.mkdir(parents=True, exist_ok=True)
    save(model, str(file))
    return file
