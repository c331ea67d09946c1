"""Fusing what several cameras see into one set of ground-plane observations per frame."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from vtwin.common.geometry import box_ground_points, boxes_truncated

__all__ = ["CameraView", "ground_observations", "merge_observations"]

FloatArray = NDArray[np.float64]


def merge_observations(
    points: ArrayLike, cameras: ArrayLike, radius: float
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Merge detections of one vehicle by overlapping cameras into one point.

    Two points from *different* cameras within ``radius`` metres are the same vehicle; groups
    are the connected components of that relation, and each group's points are averaged. Two
    points of the same camera are never merged (a camera sees two vehicles there), so a group
    that would hold two points of one camera is split back into singletons.

    Args:
        points: ``(M, 2)`` ground positions, metres.
        cameras: ``(M,)`` camera index of each point.
        radius: merge radius, metres.

    Returns:
        ``(K, 2)`` merged points and, per input point, the index of its merged point.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    cam = np.asarray(cameras).reshape(-1)
    if len(p) != len(cam):
        raise ValueError(f"cameras has {len(cam)} entries, points has {len(p)}")
    if len(p) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    pairs = cKDTree(p).query_pairs(radius, output_type="ndarray")
    pairs = pairs[cam[pairs[:, 0]] != cam[pairs[:, 1]]] if len(pairs) else pairs
    label = _components(len(p), pairs)
    # A group holding one camera twice is ambiguous: keep its points apart (its first point
    # keeps the group's label, the others become groups of their own, in order).
    _, cam_k = np.unique(cam, return_inverse=True)
    ncam = int(cam_k.max()) + 1
    members = np.bincount(label)
    cameras_in = np.bincount(np.unique(label * ncam + cam_k) // ncam, minlength=len(members))
    ambiguous = (cameras_in < members)[label]
    first = np.zeros(len(p), dtype=bool)
    first[np.unique(label, return_index=True)[1]] = True
    split = np.flatnonzero(ambiguous & ~first)
    if len(split):
        split = split[np.lexsort((split, label[split]))]
        label = label.copy()
        label[split] = int(label.max()) + 1 + np.arange(len(split))
    _, label = np.unique(label, return_inverse=True)
    k = int(label.max()) + 1
    merged = np.zeros((k, 2))
    np.add.at(merged, label, p)
    merged /= np.bincount(label, minlength=k)[:, None]
    return merged, label.astype(np.int64)


def _components(n: int, pairs: NDArray[np.int64]) -> NDArray[np.int64]:
    """Connected components of ``n`` nodes joined by ``pairs`` ``(E, 2)``: each node's label
    is its component's rank by lowest node (as scipy's ``connected_components`` numbers them),
    without building a sparse graph for the few points of one frame."""
    root = np.arange(n, dtype=np.int64)
    if len(pairs):
        a, b = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
        while True:  # each node takes the lowest root of its neighbours until none changes
            low = np.minimum(root[a], root[b])
            new = root.copy()
            np.minimum.at(new, a, low)
            np.minimum.at(new, b, low)
            new = new[new]
            if np.array_equal(new, root):
                break
            root = new
    return np.unique(root, return_inverse=True)[1].astype(np.int64)


@dataclass(frozen=True)
class CameraView:
    """What fusion needs of a camera: id, pixels-to-ground homography, image size."""

    id: str
    image_to_world: FloatArray
    width: int
    height: int


def ground_observations(
    views: Sequence[CameraView],
    boxes: Sequence[ArrayLike],
    depth_m: float = 2.0,
    merge_radius: float = 2.5,
    min_box_px: float = 0.0,
) -> tuple[FloatArray, list[tuple[str, ...]]]:
    """One frame of all cameras: boxes to ground points, duplicates merged.

    Boxes cut by the image border are dropped: their bottom centre is not on the vehicle.

    Args:
        views: the cameras, in the order of ``boxes``.
        boxes: per camera ``(M_i, >=4)`` boxes in pixels.
        depth_m: see :func:`vtwin.common.geometry.box_ground_points`.
        merge_radius: points of different cameras closer than this are one vehicle, metres.
        min_box_px: boxes less tall than this (pixels) are dropped.

    Returns:
        ``(K, 2)`` ground points and, for each, the ids of the cameras that saw it.
    """
    pts, cams = [], []
    for c, (view, b) in enumerate(zip(views, boxes, strict=True)):
        arr = np.asarray(b, dtype=np.float64)
        if arr.size == 0:
            continue
        arr = np.atleast_2d(arr)
        arr = arr[~boxes_truncated(arr, view.width, view.height)]
        # Far away, a pixel of box error is metres on the ground: small boxes are left to a
        # nearer camera.
        arr = arr[(arr[:, 3] - arr[:, 1]) >= min_box_px]
        if not len(arr):
            continue
        pts.append(box_ground_points(arr, view.image_to_world, depth_m))
        cams.append(np.full(len(arr), c))
    if not pts:
        return np.zeros((0, 2)), []
    p, cam = np.vstack(pts), np.concatenate(cams)
    merged, label = merge_observations(p, cam, merge_radius)
    seen_by: list[tuple[str, ...]] = [() for _ in range(len(merged))]
    for k, g in enumerate(label):
        name = views[int(cam[k])].id
        if name not in seen_by[g]:
            seen_by[g] = (*seen_by[g], name)
    return merged, seen_by
