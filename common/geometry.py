"""Plane geometry in the site's world frame: polylines, arc length, homographies, pinhole cameras.

All coordinates are metres in the site frame (x east, y north, z up) unless a name says pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "PinholeCamera",
    "apply_homography",
    "as_points",
    "box_ground_points",
    "box_ground_rays",
    "boxes_cut_at_bottom",
    "boxes_truncated",
    "camera_centre",
    "cut_box_ground_rays",
    "cumulative_arc_length",
    "fit_homography",
    "point_at_arc",
    "polyline_length",
    "resample_polyline",
    "tangent_at_arc",
]

FloatArray = NDArray[np.float64]


def as_points(points: ArrayLike, name: str = "points") -> FloatArray:
    """Return ``points`` as a finite ``(N, 2) float64`` array or raise ``ValueError``."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def cumulative_arc_length(points: ArrayLike) -> FloatArray:
    """Arc length from the first point to each point.

    Args:
        points: ``(N, 2)`` polyline vertices, metres.

    Returns:
        ``(N,) float64`` metres, starting at 0.
    """
    pts = as_points(points)
    if len(pts) == 0:
        return np.zeros(0)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(seg)])


def polyline_length(points: ArrayLike) -> float:
    """Total length of a polyline in metres."""
    arc = cumulative_arc_length(points)
    return float(arc[-1]) if len(arc) else 0.0


def point_at_arc(points: ArrayLike, arc: FloatArray, s: ArrayLike) -> FloatArray:
    """Positions at arc lengths ``s``; past either end, extrapolated along the end tangent.

    Args:
        points: ``(N, 2)`` vertices, N >= 2.
        arc: ``(N,)`` cumulative arc length of ``points`` (strictly increasing).
        s: arc lengths, any shape ``S``.

    Returns:
        ``S + (2,)`` positions, metres.
    """
    pts = np.asarray(points, dtype=np.float64)
    s_arr = np.asarray(s, dtype=np.float64)
    flat = s_arr.reshape(-1)
    x = np.interp(flat, arc, pts[:, 0])
    y = np.interp(flat, arc, pts[:, 1])
    out = np.stack([x, y], axis=-1)
    # np.interp clamps; continue straight past the ends (the paper's "or extrapolate").
    before = flat < arc[0]
    after = flat > arc[-1]
    if before.any():
        d = pts[1] - pts[0]
        d = d / max(float(np.hypot(*d)), 1e-12)
        out[before] = pts[0] + (flat[before] - arc[0])[:, None] * d
    if after.any():
        d = pts[-1] - pts[-2]
        d = d / max(float(np.hypot(*d)), 1e-12)
        out[after] = pts[-1] + (flat[after] - arc[-1])[:, None] * d
    return out.reshape(s_arr.shape + (2,))


def tangent_at_arc(points: ArrayLike, arc: FloatArray, s: ArrayLike) -> FloatArray:
    """Unit tangent (direction of travel) at arc lengths ``s``; shape ``S + (2,)``."""
    pts = np.asarray(points, dtype=np.float64)
    s_arr = np.asarray(s, dtype=np.float64).reshape(-1)
    seg = np.clip(np.searchsorted(arc, s_arr, side="right") - 1, 0, len(pts) - 2)
    d = pts[seg + 1] - pts[seg]
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    return d.reshape(np.shape(s) + (2,))


def resample_polyline(points: ArrayLike, spacing: float) -> FloatArray:
    """Resample a polyline evenly by arc length, keeping both endpoints.

    The step is ``length / ceil(length / spacing)``: never larger than ``spacing`` and equal
    along the whole path.

    Args:
        points: ``(N, 2)`` vertices, N >= 2, metres.
        spacing: wanted distance between samples along the path, metres (> 0).

    Returns:
        ``(M, 2) float64``, M >= 2.
    """
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0, got {spacing!r}")
    pts = as_points(points)
    if len(pts) < 2:
        raise ValueError(f"points must hold at least 2 vertices, got {len(pts)}")
    first, last = pts[0].copy(), pts[-1].copy()
    arc = cumulative_arc_length(pts)
    keep = np.concatenate([[True], np.diff(arc) > 0])
    pts, arc = pts[keep], arc[keep]
    if len(pts) < 2:
        raise ValueError("points must not all coincide")
    n_seg = max(1, int(np.ceil(arc[-1] / spacing - 1e-9)))
    s = np.linspace(0.0, arc[-1], n_seg + 1)
    out = point_at_arc(pts, arc, s)
    out[0], out[-1] = first, last
    return out


def apply_homography(h: ArrayLike, points: ArrayLike) -> FloatArray:
    """Map ``(N, 2)`` points through a ``3x3`` homography; returns ``(N, 2) float64``."""
    hm = np.asarray(h, dtype=np.float64)
    if hm.shape != (3, 3):
        raise ValueError(f"homography must be 3x3, got {hm.shape}")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    ph = pts @ hm[:, :2].T + hm[:, 2]
    w = ph[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return ph[:, :2] / w


def box_ground_rays(boxes: ArrayLike, image_to_world: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Where each box's bottom centre meets the ground, and the camera's viewing ray there.

    The ray is the unit ground direction of moving up the image from that point: away from the
    camera. A vehicle's centre lies along it (:func:`box_ground_points`), and a ground point
    from a box errs mostly along it (the box's bottom edge and the vehicle's unknown depth),
    which fusion weighs (:class:`vtwin.common.fusion.FusionConfig`).

    Args:
        boxes: ``(M, >=4)`` pixels ``x1, y1, x2, y2, ...``.
        image_to_world: 3x3 homography, pixels to ground metres.

    Returns:
        ``(M, 2)`` ground points, metres, and ``(M, 2)`` unit ray directions.
    """
    b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    foot = np.stack([(b[:, 0] + b[:, 2]) / 2, b[:, 3]], axis=1)
    g = apply_homography(image_to_world, foot)
    up = apply_homography(image_to_world, foot - [0.0, 8.0])
    ray = up - g
    norm = np.maximum(np.hypot(ray[:, 0], ray[:, 1]), 1e-9)
    return np.asarray(g, dtype=np.float64), np.asarray(ray / norm[:, None], dtype=np.float64)


def box_ground_points(
    boxes: ArrayLike, image_to_world: ArrayLike, depth_m: float = 2.0
) -> FloatArray:
    """Ground-plane positions of vehicles from their image boxes.

    The bottom centre of a box is where the vehicle's nearest side meets the road; its centre
    lies about ``depth_m`` further from the camera (measured on twin renders: 1.7-2.6 m for cars
    and vans seen from 18 m up). "Further from the camera" is the ground direction of moving up
    the image from that point (:func:`box_ground_rays`), so the homography alone is enough. The
    box centre itself is a poor choice on an oblique view: the body's height pushes it 1.5-4 m
    beyond the vehicle.

    Args:
        boxes: ``(M, >=4)`` pixels ``x1, y1, x2, y2, ...``.
        image_to_world: 3x3 homography, pixels to ground metres.
        depth_m: distance from the bottom-centre ground point to the vehicle centre.

    Returns:
        ``(M, 2) float64`` metres.
    """
    g, ray = box_ground_rays(boxes, image_to_world)
    return np.asarray(g + depth_m * ray, dtype=np.float64)


def boxes_truncated(
    boxes: ArrayLike, width: int, height: int, margin: float = 2.0
) -> NDArray[np.bool_]:
    """Boxes cut by the image border (their bottom centre is not where the vehicle is)."""
    b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    return np.asarray(
        (b[:, 0] <= margin)
        | (b[:, 1] <= margin)
        | (b[:, 2] >= width - margin)
        | (b[:, 3] >= height - margin),
        dtype=bool,
    )


def boxes_cut_at_bottom(
    boxes: ArrayLike, width: int, height: int, margin: float = 2.0
) -> NDArray[np.bool_]:
    """Boxes the bottom border cuts and no other border does (:func:`cut_box_ground_rays`)."""
    b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    return np.asarray(
        (b[:, 3] >= height - margin)
        & (b[:, 0] > margin)
        & (b[:, 1] > margin)
        & (b[:, 2] < width - margin),
        dtype=bool,
    )


def cut_box_ground_rays(
    boxes: ArrayLike,
    image_to_world: ArrayLike,
    centre: tuple[float, float, float],
    depth_m: float | ArrayLike,
    roof_m: float | ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Ground points of vehicles whose boxes the bottom border cuts, and the viewing rays there.

    The image bottom is not where such a vehicle meets the road, only a bound: its foot lies
    nearer the camera. The box's top edge still shows it: that is the far edge of the roof,
    about ``roof_m`` above the road, so where the camera's ray through the top centre is at
    that height puts the vehicle's far end, and its centre lies about ``depth_m`` nearer the
    camera. A vehicle is never further than the image bottom allows, so each point is the
    nearer of the two (along the ray of the box's bottom centre, which also gives the point
    across the ray: the top edge of a vehicle seen at an angle is off its centre). Measured on
    the twin's renders through the committed detector (seed 41 tuning suite, 1,394 such boxes):
    0.8 m along the ray (one sd, median 0.1 m), against a median 1.1 m too far (2.7 m for a
    vehicle less than half in view) from the bottom edge alone; 0.8 m across the ray, against
    0.4 m for a box no border cuts. docs/design.md, "Fusion".

    Args:
        boxes: ``(M, >=4)`` pixels ``x1, y1, x2, y2, ...``, cut by the bottom border.
        image_to_world: 3x3 homography, pixels to ground metres.
        centre: the camera's centre ``(x, y, z)``, metres, z above the road
            (:func:`camera_centre`).
        depth_m: the vehicle's far end to its centre, and its near side to its centre, m
            (one for all, or one per box).
        roof_m: height of the roof's far edge above the road, m (< the camera's height; one
            for all, or one per box).

    Returns:
        ``(M, 2)`` ground points, metres, and ``(M, 2)`` unit ray directions.
    """
    b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    foot, ray = box_ground_rays(b, image_to_world)
    c = np.asarray(centre, dtype=np.float64)
    roof_h = np.asarray(roof_m, dtype=np.float64)
    depth = np.asarray(depth_m, dtype=np.float64)
    if not np.all((0 <= roof_h) & (roof_h < c[2])):
        raise ValueError(f"roof_m must be in [0, {c[2]:g}) (the camera's height), got {roof_m!r}")
    top = apply_homography(image_to_world, np.stack([(b[:, 0] + b[:, 2]) / 2, b[:, 1]], axis=1))
    roof = c[:2] + (top - c[:2]) * ((c[2] - roof_h) / c[2])[..., None]
    along = np.minimum(np.einsum("ij,ij->i", roof - foot, ray) - depth, depth)
    return np.asarray(foot + along[:, None] * ray, dtype=np.float64), ray


def camera_centre(
    image_to_world: ArrayLike, width: int, height: int
) -> tuple[float, float, float] | None:
    """The centre of a camera, metres (z above the road), from its ground homography alone.

    A homography of the ground plane is ``K [r1 r2 t]`` up to scale; with square pixels, no skew
    and the principal point at the image centre (true of nearly every camera), the two columns
    of a rotation being orthogonal and of one length fix the focal length, and with it the
    pose. Returns None where they do not (a degenerate or mirrored homography, a view at the
    horizon).

    Args:
        image_to_world: 3x3 homography, pixels to ground metres.
        width, height: image size, pixels.
    """
    g = np.linalg.inv(np.asarray(image_to_world, dtype=np.float64))
    g = np.array([[1.0, 0.0, -width / 2], [0.0, 1.0, -height / 2], [0.0, 0.0, 1.0]]) @ g
    g1, g2 = g[:, 0], g[:, 1]
    # With w = 1 / f^2: w (x1 x2 + y1 y2) + z1 z2 = 0 and w (|xy1|^2 - |xy2|^2) + z1^2 - z2^2 = 0.
    a = np.array([g1[0] * g2[0] + g1[1] * g2[1], g1[0] ** 2 + g1[1] ** 2 - g2[0] ** 2 - g2[1] ** 2])
    c = np.array([g1[2] * g2[2], g1[2] ** 2 - g2[2] ** 2])
    if not float(a @ a) > 1e-18:
        return None
    w = -float(a @ c) / float(a @ a)
    if not w > 0:
        return None
    m = np.diag([np.sqrt(w), np.sqrt(w), 1.0]) @ g  # [r1 r2 t], up to scale
    m /= np.sqrt(np.linalg.norm(m[:, 0]) * np.linalg.norm(m[:, 1]))
    seen = apply_homography(image_to_world, [[width / 2, height / 2]])[0]
    if not np.all(np.isfinite(seen)):
        return None
    for sign in (1.0, -1.0):
        r1, r2, t = sign * m[:, 0], sign * m[:, 1], sign * m[:, 2]
        r = np.column_stack([r1, r2, np.cross(r1, r2)])
        centre = -r.T @ t
        ahead = float((r1 * seen[0] + r2 * seen[1] + t)[2])  # depth of the image centre's point
        if centre[2] > 0 and ahead > 0:
            return (float(centre[0]), float(centre[1]), float(centre[2]))
    return None


def fit_homography(src: ArrayLike, dst: ArrayLike) -> FloatArray:
    """Least-squares homography (DLT) mapping ``src`` to ``dst``; both ``(N, 2)``, N >= 4.

    Both point sets are first normalised (Hartley: centred, mean distance sqrt 2), so that
    pixels in the hundreds and metres in the tens weigh alike.
    """
    a = as_points(src, "src")
    b = as_points(dst, "dst")
    if len(a) != len(b) or len(a) < 4:
        raise ValueError(f"need >= 4 point pairs of equal count, got {len(a)} and {len(b)}")
    ta, tb = _normaliser(a), _normaliser(b)
    an, bn = apply_homography(ta, a), apply_homography(tb, b)
    x, y, u, v = an[:, 0], an[:, 1], bn[:, 0], bn[:, 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    rows = np.zeros((2 * len(a), 9))
    rows[0::2] = np.column_stack([-x, -y, -one, zero, zero, zero, u * x, u * y, u])
    rows[1::2] = np.column_stack([zero, zero, zero, -x, -y, -one, v * x, v * y, v])
    _, _, vt = np.linalg.svd(rows)
    hm = np.linalg.inv(tb) @ vt[-1].reshape(3, 3) @ ta
    if abs(hm[2, 2]) < 1e-15 or not np.all(np.isfinite(hm)):
        raise ValueError("the points give no usable homography")
    return np.asarray(hm / hm[2, 2], dtype=np.float64)


def _normaliser(p: FloatArray) -> FloatArray:
    c = p.mean(axis=0)
    d = float(np.mean(np.hypot(*(p - c).T)))
    s = np.sqrt(2.0) / d if d > 1e-12 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera looking at the ground plane z = 0.

    Attributes:
        fx, fy, cx, cy: intrinsics in pixels.
        position: camera centre ``(x, y, z)`` in metres, z above the ground.
        yaw_deg: heading of the optical axis, degrees counter-clockwise from +x (east).
        pitch_deg: tilt below the horizon, degrees (90 looks straight down).
        roll_deg: rotation about the optical axis, degrees.
        width, height: image size in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    position: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float
    roll_deg: float = 0.0
    width: int = 1280
    height: int = 720

    def rotation(self) -> FloatArray:
        """World-to-camera rotation ``(3, 3)``; camera axes x right, y down, z forward."""
        yaw, pitch, roll = np.radians([self.yaw_deg, self.pitch_deg, self.roll_deg])
        fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.cross(fwd, right)
        r = np.stack([right, down, fwd])
        c, s = np.cos(roll), np.sin(roll)
        roll_m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return np.asarray(roll_m @ r, dtype=np.float64)

    def intrinsics(self) -> FloatArray:
        """Camera matrix ``K`` (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points3: ArrayLike) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Project world points ``(N, 3)`` to pixels ``(N, 2)``; also a mask of points in front."""
        p = np.asarray(points3, dtype=np.float64).reshape(-1, 3)
        cam = (p - np.asarray(self.position)) @ self.rotation().T
        front = cam[:, 2] > 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ self.intrinsics().T)[:, :2] / cam[:, 2:3]
        return uv, front

    def world_to_image(self) -> FloatArray:
        """Homography from ground-plane metres ``(x, y)`` to pixels."""
        r = self.rotation()
        t = -r @ np.asarray(self.position, dtype=np.float64)
        hm = self.intrinsics() @ np.column_stack([r[:, 0], r[:, 1], t])
        return np.asarray(hm / hm[2, 2], dtype=np.float64)

    def image_to_world(self) -> FloatArray:
        """Homography from pixels to ground-plane metres ``(x, y)``."""
        hm = np.linalg.inv(self.world_to_image())
        return np.asarray(hm / hm[2, 2], dtype=np.float64)
