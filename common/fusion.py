"""Fusing what several cameras see into one set of ground-plane observations per frame."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from vtwin.common.geometry import (
    box_ground_rays,
    boxes_cut_at_bottom,
    boxes_truncated,
    cut_box_ground_rays,
)

__all__ = ["CameraView", "FusionConfig", "ground_observations", "merge_observations"]

FloatArray = NDArray[np.float64]


def _by_class(
    boxes: ArrayLike, names: Mapping[int, str] | None, table: Mapping[str, float], default: float
) -> FloatArray:
    """Per box ``(M, >=4)``: ``table``'s value for the name ``names`` gives its class
    (column 5), else ``default``."""
    b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    out = np.full(len(b), default)
    if names and table and b.shape[1] > 5:
        for cls, name in names.items():
            value = table.get(name)
            if value is not None:
                out[b[:, 5] == cls] = value
    return out


@dataclass(frozen=True)
class FusionConfig:
    """How boxes become ground points and when points of two cameras are one vehicle.

    A camera's ground point of a vehicle errs mostly along the camera's viewing ray on the
    ground (where the box's bottom edge falls, how deep the vehicle is seen from there) and
    little across it. Measured on the twin's renders through the committed detector (our town,
    seed 41 tuning suite, 33,258 boxes matched to their vehicles): 0.9-1.0 m along (one standard
    deviation; 5-95% -1.9 to 1.4 m), 0.4 m across. Two points of different cameras are one
    vehicle when their difference, measured against the sum of the two cameras' errors, is
    within ``gate`` standard deviations: seen from two sides, a vehicle's points may lie 3-4 m
    apart along the rays and still be one, while two cars side by side, 3 m apart across the
    rays, stay two. docs/design.md, "Fusion".

    Attributes:
        depth_m: box bottom-centre to vehicle centre on the ground, m
            (:func:`vtwin.common.geometry.box_ground_points`): a car's, and any vehicle's
            whose class ``class_depth_m`` does not name.
        class_depth_m: the same per class name, ``(name, m)`` pairs (a tuple, so the
            settings stay hashable and picklable), where the detector names its classes
            (:attr:`vtwin.common.messages.DetectionsMessage.classes`). Measured on the seed
            41 tuning video's sub-streams through the committed detector (boxes matched to
            their vehicles, medians): car 2.1, van 2.3, bus 4.5 m (a bus seen by one camera
            was placed 2-2.5 m towards it with a car's depth; two cameras from opposite sides
            cancel, so its point jumped as cameras came and went). COCO's ``truck`` is not
            measured and takes ``depth_m``.
        min_box_px: boxes less tall than this are dropped, px (far away, a pixel of box error
            is metres on the ground: small boxes are left to a nearer camera).
        along_m: a point's error along its camera's viewing ray, one standard deviation, m.
        across_m: its error across the ray, m.
        gate: points closer than this many standard deviations merge (3: 99% of one
            vehicle's pairs of points, for errors as measured).
        roof_m: height of a vehicle's roof above the road, m: a box cut only by the bottom
            border is placed from its top edge (:func:`vtwin.common.geometry.cut_box_ground_rays`;
            1.5, a car's); 0 drops such boxes, as every other box a border cuts is.
        class_roof_m: the same per class name, as ``class_depth_m`` (the twin's van 2.3 and
            bus 3.1 m).
        cut_along_m, cut_across_m: such a box's point's errors along and across the ray, one
            sd, m (measured as ``along_m`` was: 0.8 and 0.8).
    """

    depth_m: float = 2.0
    class_depth_m: tuple[tuple[str, float], ...] = (("van", 2.3), ("bus", 4.5))
    min_box_px: float = 0.0
    along_m: float = 1.0
    across_m: float = 0.4
    gate: float = 3.0
    roof_m: float = 1.5
    class_roof_m: tuple[tuple[str, float], ...] = (("van", 2.3), ("bus", 3.1))
    cut_along_m: float = 0.8
    cut_across_m: float = 0.8

    def __post_init__(self) -> None:
        for name in ("along_m", "across_m", "gate", "cut_along_m", "cut_across_m"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        for name in ("depth_m", "min_box_px", "roof_m"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        for table in ("class_depth_m", "class_roof_m"):
            for cls, value in getattr(self, table):
                if not value >= 0:
                    raise ValueError(f"{table}[{cls!r}] must be >= 0, got {value!r}")

    def depths(self, boxes: ArrayLike, names: Mapping[int, str] | None) -> FloatArray:
        """``(M,)`` bottom-centre-to-centre depth of each box ``(M, >=4)``: by its class
        (column 5) where ``names`` names it and ``class_depth_m`` has that name, else
        ``depth_m``."""
        return _by_class(boxes, names, dict(self.class_depth_m), self.depth_m)

    def roofs(self, boxes: ArrayLike, names: Mapping[int, str] | None) -> FloatArray:
        """``(M,)`` roof height of each box's vehicle: ``class_roof_m`` by class as
        :meth:`depths`, else ``roof_m``."""
        return _by_class(boxes, names, dict(self.class_roof_m), self.roof_m)

    def covariances(self, rays: ArrayLike, errors: ArrayLike | None = None) -> FloatArray:
        """``(M, 2, 2)`` error covariance of points seen along unit ``rays`` ``(M, 2)``, each
        with its ``errors`` ``(M, 2)`` (along, across its ray, one sd, m; default
        ``along_m``, ``across_m``)."""
        r = np.asarray(rays, dtype=np.float64).reshape(-1, 2)
        rr = r[:, :, None] * r[:, None, :]
        e = np.asarray((self.along_m, self.across_m) if errors is None else errors, np.float64)
        along, across = e.reshape(-1, 2)[:, 0, None, None], e.reshape(-1, 2)[:, 1, None, None]
        return np.asarray(along**2 * rr + across**2 * (np.eye(2) - rr))


def merge_observations(
    points: ArrayLike,
    cameras: ArrayLike,
    rays: ArrayLike,
    config: FusionConfig | None = None,
    errors: ArrayLike | None = None,
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Merge detections of one vehicle by overlapping cameras into one point.

    Every pair of points of *different* cameras within the gate
    (:class:`FusionConfig`: their difference against the sum of both error covariances) is a
    candidate; candidates join groups closest first, and a join that would put one camera
    twice in a group is skipped (a camera sees two vehicles there, so each of its points finds
    its own partner from the other camera). A group's point is the error-weighted mean of its
    points: each camera contributes its accuracy across its ray.

    Args:
        points: ``(M, 2)`` ground positions, metres.
        cameras: ``(M,)`` camera index of each point.
        rays: ``(M, 2)`` unit viewing ray on the ground at each point
            (:func:`vtwin.common.geometry.box_ground_rays`).
        config: the errors and gate (default :class:`FusionConfig`).
        errors: ``(M, 2)`` each point's own error along and across its ray (one sd, m), where
            they differ from ``config``'s (default: ``config``'s for all).

    Returns:
        ``(K, 2)`` merged points (groups in the order of their first point) and, per input
        point, the index of its merged point.
    """
    cfg = config or FusionConfig()
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    cam = np.asarray(cameras).reshape(-1)
    r = np.asarray(rays, dtype=np.float64).reshape(-1, 2)
    if len(p) != len(cam) or len(p) != len(r):
        raise ValueError(f"cameras has {len(cam)} entries, rays {len(r)}, points {len(p)}")
    if len(p) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    cov = cfg.covariances(r, errors)
    # No pair further apart than the gate over the largest error can pass it.
    largest = max(cfg.along_m, cfg.across_m) if errors is None else float(np.max(errors))
    reach = cfg.gate * np.sqrt(2.0) * largest
    pairs = cKDTree(p).query_pairs(reach, output_type="ndarray").reshape(-1, 2)
    pairs = pairs[cam[pairs[:, 0]] != cam[pairs[:, 1]]]
    d2 = _mahalanobis2(p[pairs[:, 0]] - p[pairs[:, 1]], cov[pairs[:, 0]] + cov[pairs[:, 1]])
    ok = d2 <= cfg.gate**2
    pairs, d2 = pairs[ok], d2[ok]
    # Joining closest first ends in the connected components of the candidates wherever a
    # component holds each camera once (nearly always); only the others need the joins one by
    # one.
    root = _lowest_in_component(len(p), pairs)
    _, comp = np.unique(root, return_inverse=True)
    n_comp = int(comp.max()) + 1
    _, cam_k = np.unique(cam, return_inverse=True)
    ncam = int(cam_k.max()) + 1
    cameras_in = np.bincount(np.unique(comp * ncam + cam_k) // ncam, minlength=n_comp)
    ambiguous = (cameras_in < np.bincount(comp, minlength=n_comp))[comp]
    if ambiguous.any():
        root[ambiguous] = np.flatnonzero(ambiguous)
        inside = ambiguous[pairs[:, 0]]
        root = _join_closest_first(root, cam_k, ncam, pairs[inside], d2[inside])
    _, label = np.unique(root, return_inverse=True)
    k = int(label.max()) + 1
    info = np.linalg.inv(cov)
    info_sum = np.zeros((k, 2, 2))
    np.add.at(info_sum, label, info)
    weighted = np.zeros((k, 2))
    np.add.at(weighted, label, np.einsum("nij,nj->ni", info, p))
    merged = np.linalg.solve(info_sum, weighted[:, :, None])[:, :, 0]
    return np.asarray(merged, dtype=np.float64), label.astype(np.int64)


def _join_closest_first(
    root: NDArray[np.int64],
    cam: NDArray[np.int64],
    ncam: int,
    pairs: NDArray[np.int64],
    d2: FloatArray,
) -> NDArray[np.int64]:
    """Join the points of ``pairs`` into groups, closest pair first (ties in index order),
    skipping a join that would hold one camera twice; ``root`` gives each point its group's
    lowest point (a point of no pair is its own). Returns the new ``root``.

    In rounds, all at once: every pair of groups joined by the closest pair either group can
    still take joins. That is the one-by-one order's result: a group only grows, so a join it
    could not take stays impossible, and no closer join can reach either group first.
    """
    n = len(root)
    rank = np.empty(len(pairs), dtype=np.int64)
    rank[np.lexsort((pairs[:, 1], pairs[:, 0], d2))] = np.arange(len(pairs))
    # The cameras of each group (by its root), 64 to a word.
    holds = np.zeros((n, (ncam + 63) // 64), dtype=np.uint64)
    np.bitwise_or.at(
        holds, (root, cam // 64), np.left_shift(np.uint64(1), (cam % 64).astype(np.uint64))
    )
    while len(pairs):
        ga, gb = root[pairs[:, 0]], root[pairs[:, 1]]
        live = (ga != gb) & ~np.any(holds[ga] & holds[gb] != 0, axis=1)
        pairs, rank, ga, gb = pairs[live], rank[live], ga[live], gb[live]
        if not len(pairs):
            break
        best = np.full(n, np.iinfo(np.int64).max)
        np.minimum.at(best, ga, rank)
        np.minimum.at(best, gb, rank)
        take = (best[ga] == rank) & (best[gb] == rank)
        lo, hi = np.minimum(ga[take], gb[take]), np.maximum(ga[take], gb[take])
        holds[lo] |= holds[hi]
        root[hi] = lo
        while not np.array_equal(root[root], root):  # every point straight to its root
            root = root[root]
    return root


def _lowest_in_component(n: int, pairs: NDArray[np.int64]) -> NDArray[np.int64]:
    """Connected components of ``n`` nodes joined by ``pairs`` ``(E, 2)``: for each node, the
    lowest node of its component, without building a sparse graph for the few points of one
    frame."""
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
    return root


def _mahalanobis2(d: FloatArray, s: FloatArray) -> FloatArray:
    """``d_k^T s_k^-1 d_k`` for ``(N, 2)`` differences and ``(N, 2, 2)`` covariances."""
    a, b, c = s[:, 0, 0], s[:, 0, 1], s[:, 1, 1]
    det = a * c - b * b
    x, y = d[:, 0], d[:, 1]
    return np.asarray((c * x * x - 2 * b * x * y + a * y * y) / det)


@dataclass(frozen=True)
class CameraView:
    """What fusion needs of a camera: id, pixels-to-ground homography, image size, and where
    the camera is (``centre``, metres, z above the road; None where unknown: then boxes the
    bottom border cuts are dropped)."""

    id: str
    image_to_world: FloatArray
    width: int
    height: int
    centre: tuple[float, float, float] | None = None


def ground_observations(
    views: Sequence[CameraView],
    boxes: Sequence[ArrayLike],
    config: FusionConfig | None = None,
    classes: Sequence[Mapping[int, str] | None] | None = None,
) -> tuple[FloatArray, list[tuple[str, ...]]]:
    """One frame of all cameras: boxes to ground points, duplicates merged.

    Boxes cut by the image border are dropped: their bottom centre is not on the vehicle.
    Those cut by the bottom border alone are kept where the view knows its camera's centre and
    ``config.roof_m`` is set: a vehicle coming into view there is placed from its box's top
    edge (:func:`vtwin.common.geometry.cut_box_ground_rays`) half a second before its whole
    box is in view. Boxes less tall than ``config.min_box_px`` are dropped.

    Args:
        views: the cameras, in the order of ``boxes``.
        boxes: per camera ``(M_i, >=4)`` boxes in pixels (a 6th column: the class index).
        config: see :class:`FusionConfig` (default: its defaults).
        classes: per camera, the name of each class index (:meth:`FusionConfig.depths`);
            None: every box at ``depth_m``.

    Returns:
        ``(K, 2)`` ground points and, for each, the ids of the cameras that saw it.
    """
    cfg = config or FusionConfig()
    pts, cams, rays, errs = [], [], [], []
    for c, (view, b) in enumerate(zip(views, boxes, strict=True)):
        arr = np.asarray(b, dtype=np.float64)
        if arr.size == 0:
            continue
        arr = np.atleast_2d(arr)
        arr = arr[(arr[:, 3] - arr[:, 1]) >= cfg.min_box_px]
        cut = boxes_truncated(arr, view.width, view.height)
        whole = arr[~cut]
        names = classes[c] if classes is not None else None
        if len(whole):
            foot, ray = box_ground_rays(whole, view.image_to_world)
            pts.append(foot + cfg.depths(whole, names)[:, None] * ray)
            rays.append(ray)
            cams.append(np.full(len(whole), c))
            errs.append(np.tile([cfg.along_m, cfg.across_m], (len(whole), 1)))
        # Placed from the top edge only by a roof below the camera (roof_m 0: dropped).
        if view.centre is None or not 0 < cfg.roof_m < view.centre[2] or not cut.any():
            continue
        low = arr[boxes_cut_at_bottom(arr, view.width, view.height)]  # among the cut ones
        roofs = cfg.roofs(low, names) if len(low) else np.zeros(0)
        placed = (roofs > 0) & (roofs < view.centre[2])  # a roof at the camera places nothing
        low, roofs = low[placed], roofs[placed]
        if len(low):
            point, ray = cut_box_ground_rays(
                low, view.image_to_world, view.centre, cfg.depths(low, names), roofs
            )
            pts.append(point)
            rays.append(ray)
            cams.append(np.full(len(low), c))
            errs.append(np.tile([cfg.cut_along_m, cfg.cut_across_m], (len(low), 1)))
    if not pts:
        return np.zeros((0, 2)), []
    p, cam = np.vstack(pts), np.concatenate(cams)
    merged, label = merge_observations(p, cam, np.vstack(rays), cfg, np.vstack(errs))
    seen_by: list[tuple[str, ...]] = [() for _ in range(len(merged))]
    for k, g in enumerate(label):
        name = views[int(cam[k])].id
        if name not in seen_by[g]:
            seen_by[g] = (*seen_by[g], name)
    return merged, seen_by
