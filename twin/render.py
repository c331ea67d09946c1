"""What a virtual camera sees: roads, markings, trees, poles and vehicles as shaded 3D boxes.

All geometry is projected with the camera's pinhole model and filled as polygons with OpenCV;
no full image is warped per frame. The static scene (sky, ground, asphalt, markings and a
pre-darkened copy for shadows) is drawn once per camera and lighting; per frame we copy it, draw
shadows, then every vehicle and occluder back to front (painter's algorithm), keeping an id
buffer to measure how much of each vehicle is visible. Sensor noise comes from a bank of noise
frames; compression artefacts come from the video codec.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from vtwin.common.geometry import PinholeCamera
from vtwin.twin.network import Network

__all__ = ["LIGHTINGS", "CameraRenderer", "Lighting", "Occluder", "RenderedFrame", "StaticScene"]

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]
NEAR = 0.5


@dataclass(frozen=True)
class Lighting:
    """Sun direction, light levels, colour tint (BGR gains) and sensor noise."""

    name: str
    sun_azimuth_deg: float
    sun_elevation_deg: float
    ambient: float
    diffuse: float
    tint: tuple[float, float, float]
    shadow: float  # brightness left in shadow (1 = no shadow)
    noise: float  # sensor noise, grey levels (std)

    def sun(self) -> FloatArray:
        az, el = np.radians([self.sun_azimuth_deg, self.sun_elevation_deg])
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


LIGHTINGS = {
    "day": Lighting("day", 135.0, 50.0, 0.55, 0.55, (1.0, 1.0, 1.0), 0.55, 2.5),
    "dusk": Lighting("dusk", 250.0, 12.0, 0.35, 0.45, (0.75, 0.85, 1.05), 0.7, 4.0),
    "overcast": Lighting("overcast", 90.0, 70.0, 0.8, 0.15, (1.0, 0.97, 0.95), 0.9, 3.0),
}

ASPHALT = (78, 80, 82)
GRASS = (70, 120, 85)
SKY = (215, 185, 150)
MARKING = (235, 235, 235)
GLASS = (60, 45, 40)


@dataclass(frozen=True)
class Occluder:
    """A tree (trunk + canopy) or a pole standing at ``xy``."""

    kind: str
    xy: tuple[float, float]
    height: float
    radius: float


@dataclass
class StaticScene:
    """World geometry of the road surface and roadside objects, shared by all cameras."""

    asphalt: list[FloatArray]
    markings: list[FloatArray]
    occluders: list[Occluder]

    @classmethod
    def from_network(cls, net: Network, seed: int = 0, n_occluders: int = 60) -> StaticScene:
        asphalt = [j.shape for j in net.junctions.values() if len(j.shape) >= 3]
        markings = []
        lanes = [ln for e in net.edges.values() for ln in e.lanes]
        lanes += list(net.internal_lanes.values())
        for ln in lanes:
            asphalt.append(_strip(ln.shape, -ln.width / 2, ln.width / 2))
        pairs = {(e.from_node, e.to_node) for e in net.edges.values()}
        for e in net.edges.values():
            for ln in e.lanes:
                if ln.index == 0:  # solid edge line on the right
                    markings.append(_strip(ln.shape, ln.width / 2 - 0.35, ln.width / 2 - 0.2))
                if ln.index == len(e.lanes) - 1 and (e.to_node, e.from_node) in pairs:
                    # dashed centre line on the left of the leftmost lane of a two-way road
                    markings += _dashes(ln.shape, -ln.width / 2, 0.12, 3.0, 6.0)
                elif ln.index < len(e.lanes) - 1:
                    markings += _dashes(ln.shape, -ln.width / 2, 0.12, 3.0, 9.0)
        rng = np.random.default_rng(seed)
        pts = np.vstack([ln.shape for ln in lanes])
        dense = np.vstack([_densify(ln.shape, 1.0) for ln in lanes])
        tree = cKDTree(dense)
        occ: list[Occluder] = []
        tries = 0
        while len(occ) < n_occluders and tries < 50 * n_occluders:
            tries += 1
            base = pts[rng.integers(len(pts))]
            xy = base + rng.uniform(-14, 14, 2)
            d, _ = tree.query(xy)
            if not 4.0 < d < 12.0:
                continue
            if occ and min(np.hypot(xy[0] - o.xy[0], xy[1] - o.xy[1]) for o in occ) < 6.0:
                continue
            if rng.random() < 0.7:
                occ.append(
                    Occluder(
                        "tree",
                        (float(xy[0]), float(xy[1])),
                        float(rng.uniform(5, 8)),
                        float(rng.uniform(1.8, 3.0)),
                    )
                )
            else:
                occ.append(
                    Occluder("pole", (float(xy[0]), float(xy[1])), float(rng.uniform(6, 9)), 0.12)
                )
        return cls(asphalt, markings, occ)


def _densify(line: FloatArray, step: float) -> FloatArray:
    seg = np.hypot(*np.diff(line, axis=0).T)
    out = [line[:1]]
    for k, length in enumerate(seg):
        n = max(1, int(np.ceil(length / step)))
        u = np.linspace(0, 1, n + 1)[1:, None]
        out.append(line[k] + u * (line[k + 1] - line[k]))
    return np.vstack(out)


def _offset(line: FloatArray, d: float) -> FloatArray:
    """Offset a polyline to the right by ``d`` metres (left when negative)."""
    t = np.gradient(line, axis=0)
    t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
    right = np.stack([t[:, 1], -t[:, 0]], axis=1)
    return np.asarray(line + d * right, dtype=np.float64)


def _strip(line: FloatArray, d_left: float, d_right: float) -> FloatArray:
    return np.vstack([_offset(line, d_left), _offset(line, d_right)[::-1]])


def _dashes(line: FloatArray, d: float, w: float, dash: float, period: float) -> list[FloatArray]:
    dense = _densify(line, 0.5)
    arc = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
    out = []
    s = period / 2
    while s + dash < arc[-1]:
        sel = (arc >= s) & (arc <= s + dash)
        if sel.sum() >= 2:
            out.append(_strip(dense[sel], d - w / 2, d + w / 2))
        s += period
    return out


@dataclass(frozen=True)
class RenderedFrame:
    """An image and, per drawn vehicle, its box ``(x1, y1, x2, y2)`` and visible fraction."""

    image: Image
    vehicle: NDArray[np.int32]
    boxes: FloatArray  # (M, 5): x1, y1, x2, y2, visible fraction


# Body parts of each vehicle type: (front offset, length, width, z0, z1) as fractions of the
# body's length/width/height, and which faces are glass.
_PARTS: dict[str, list[tuple[tuple[float, float, float, float, float], bool | str]]] = {
    "car": [((0.0, 1.0, 1.0, 0.12, 0.55), False), ((-0.08, 0.52, 0.88, 0.55, 1.0), True)],
    "van": [((0.0, 1.0, 1.0, 0.1, 0.5), False), ((0.0, 1.0, 1.0, 0.5, 1.0), "front")],
    "bus": [
        ((0.0, 1.0, 1.0, 0.08, 0.45), False),
        ((0.0, 1.0, 1.0, 0.45, 0.82), True),
        ((0.0, 1.0, 1.0, 0.82, 1.0), False),
    ],
}


def _box_corners(
    x: float, y: float, h: float, length: float, width: float, z0: float, z1: float, fwd_off: float
) -> FloatArray:
    c, s = np.cos(h), np.sin(h)
    f, r = np.array([c, s]), np.array([s, -c])
    ctr = np.array([x, y]) + fwd_off * f
    base = [
        ctr + f * length / 2 + r * width / 2,
        ctr - f * length / 2 + r * width / 2,
        ctr - f * length / 2 - r * width / 2,
        ctr + f * length / 2 - r * width / 2,
    ]
    bottom = [np.array([p[0], p[1], z0]) for p in base]
    top = [np.array([p[0], p[1], z1]) for p in base]
    return np.asarray(bottom + top, dtype=np.float64)


# Faces of a box by corner index (see _box_corners), with a name for glass selection.
_FACES = [
    ((4, 5, 6, 7), "top"),
    ((0, 1, 5, 4), "right"),
    ((1, 2, 6, 5), "back"),
    ((2, 3, 7, 6), "left"),
    ((3, 0, 4, 7), "front"),
]
_FACE_IDX = np.array([f for f, _ in _FACES])


class CameraRenderer:
    """Renders frames for one camera under one lighting."""

    def __init__(
        self,
        camera: PinholeCamera,
        scene: StaticScene,
        lighting: Lighting,
        seed: int = 0,
        noise_frames: int = 6,
    ) -> None:
        self.camera = camera
        self.scene = scene
        self.light = lighting
        self._r = camera.rotation()
        self._t = -self._r @ np.asarray(camera.position, dtype=np.float64)
        self._k = camera.intrinsics()
        self._cam_pos = np.asarray(camera.position, dtype=np.float64)
        self.background = self._draw_background()
        self._sprites = self._occluder_sprites()
        gain = lighting.shadow
        self.shadowed = np.clip(self.background.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        rng = np.random.default_rng(seed)
        h, w = camera.height, camera.width
        # Sensor noise, grey, at half resolution and smoothed up: real sensor noise after the
        # camera's own processing is spatially correlated, and independent per-pixel noise
        # would make every video several times larger for no realism.
        self._noise = []
        for _ in range(noise_frames):
            n = rng.normal(0, lighting.noise, ((h + 1) // 2, (w + 1) // 2)).astype(np.float32)
            up = cv2.resize(n, (w, h), interpolation=cv2.INTER_LINEAR)
            grey = np.clip(up + 16, 0, 32).astype(np.uint8)[:, :, None]
            self._noise.append(np.repeat(grey, 3, axis=2))
        self._noise_bias = np.full((h, w, 3), 16, dtype=np.uint8)
        self._frame_no = 0

    def restart(self) -> None:
        """Start the noise sequence over, as for a new video."""
        self._frame_no = 0

    # ---- projection ----------------------------------------------------------------------------

    def to_cam(self, pts3: FloatArray) -> FloatArray:
        return np.asarray(pts3 @ self._r.T + self._t, dtype=np.float64)

    def _project_cam(self, cam: FloatArray) -> FloatArray:
        uv = cam @ self._k.T
        return np.asarray(uv[:, :2] / uv[:, 2:3], dtype=np.float64)

    def _ground_poly(self, img: Image, poly2: FloatArray, colour: tuple[int, ...]) -> None:
        pts3 = np.column_stack([poly2, np.zeros(len(poly2))])
        cam = _clip_near(self.to_cam(pts3), NEAR)
        if len(cam) < 3:
            return
        uv = self._project_cam(cam)
        if not np.all(np.isfinite(uv)) or np.abs(uv).max() > 1e7:
            return
        cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], colour, cv2.LINE_AA, shift=4)

    def _shade(self, colour: Sequence[float], normal: FloatArray) -> tuple[int, int, int]:
        lt = self.light
        k = lt.ambient + lt.diffuse * max(0.0, float(normal @ lt.sun()))
        return tuple(int(min(255, c * k * g)) for c, g in zip(colour, lt.tint, strict=True))  # type: ignore[return-value]

    def _occluder_sprites(
        self,
    ) -> list[tuple[float, tuple[int, int, int, int], Image, NDArray[np.bool_]]]:
        """Draw the static occluders into the background, far to near, and keep each one's
        pixels so it can be pasted again over a vehicle that drives behind it."""
        cam = self.camera
        sprites = []
        order = sorted(
            self.scene.occluders,
            key=lambda o: -np.hypot(o.xy[0] - cam.position[0], o.xy[1] - cam.position[1]),
        )
        for occ in order:
            canvas = np.zeros_like(self.background)
            mask = np.zeros((cam.height, cam.width), dtype=np.uint16)
            self._draw_occluder(canvas, mask, occ, mark=1)
            ys, xs = np.nonzero(mask)
            if not len(ys):
                continue
            y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
            m = mask[y0:y1, x0:x1] > 0
            pix = canvas[y0:y1, x0:x1].copy()
            self.background[y0:y1, x0:x1][m] = pix[m]
            dist = float(np.hypot(occ.xy[0] - cam.position[0], occ.xy[1] - cam.position[1]))
            sprites.append((dist, (y0, y1, x0, x1), pix, m))
        return sprites

    def _draw_background(self) -> Image:
        cam = self.camera
        img = np.empty((cam.height, cam.width, 3), dtype=np.uint8)
        img[:] = self._shade(SKY, np.array([0.0, 0.0, 1.0]))
        big = 1500.0
        cx, cy = cam.position[0], cam.position[1]
        ground = np.array(
            [[cx - big, cy - big], [cx + big, cy - big], [cx + big, cy + big], [cx - big, cy + big]]
        )
        up = np.array([0.0, 0.0, 1.0])
        self._ground_poly(img, ground, self._shade(GRASS, up))
        for poly in self.scene.asphalt:
            self._ground_poly(img, poly, self._shade(ASPHALT, up))
        for poly in self.scene.markings:
            self._ground_poly(img, poly, self._shade(MARKING, up))
        return img

    # ---- per frame -----------------------------------------------------------------------------

    def render(
        self,
        vehicles: Sequence[
            tuple[int, str, tuple[int, int, int], float, float, float, float, float, float]
        ],
        noise: bool = True,
        draw: bool = True,
    ) -> RenderedFrame:
        """Draw one frame.

        Args:
            vehicles: rows ``(index, type, colour BGR, x, y, heading, length, width, height)``.
            noise: add sensor noise.
            draw: False computes boxes and visibility only (the image is the background).
        """
        cam = self.camera
        img = self.background.copy() if draw else self.background
        ids = np.zeros((cam.height, cam.width), dtype=np.uint16)
        objects: list[tuple[float, str, Any]] = []
        sun = self.light.sun()
        drawn: list[tuple[int, FloatArray, float]] = []
        for row in vehicles:
            idx, vtype, colour, x, y, h, length, width, height = row
            parts = []
            for (off, lf, wf, z0, z1), glass in _PARTS.get(vtype, _PARTS["car"]):
                corners = _box_corners(
                    x, y, h, length * lf, width * wf, height * z0, height * z1, off * length
                )
                parts.append((corners, glass))
            allc = np.vstack([p[0] for p in parts])
            cc = self.to_cam(allc)
            if np.any(cc[:, 2] < NEAR):
                continue
            uv = self._project_cam(cc)
            if (
                uv[:, 0].max() < 0
                or uv[:, 1].max() < 0
                or uv[:, 0].min() >= cam.width
                or uv[:, 1].min() >= cam.height
            ):
                continue
            if draw:
                self._shadow(img, allc, sun)
            dist = float(np.hypot(x - cam.position[0], y - cam.position[1]))
            objects.append((dist, "vehicle", (idx, colour, parts, uv, h)))
        for sprite in self._sprites:
            objects.append((sprite[0], "occluder", sprite))
        boxes_so_far: list[tuple[float, float, float, float]] = []
        for _, kind, obj in sorted(objects, key=lambda o: -o[0]):
            if kind == "vehicle":
                idx, colour, parts, uv, h = obj
                hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
                for corners, glass in parts if draw else ():
                    self._draw_box(img, corners, h, colour, glass)
                cv2.fillConvexPoly(ids, hull, int(idx) + 1, cv2.LINE_8, shift=4)
                area = float(cv2.contourArea(cv2.convexHull(uv.astype(np.float32))))
                drawn.append((int(idx), uv, area))
                lo, hi = uv.min(axis=0), uv.max(axis=0)
                boxes_so_far.append((lo[0], lo[1], hi[0], hi[1]))
            else:
                # The occluder is already in the background; paste it again only where
                # something drawn so far (hence farther away) may have covered it, and then
                # count it as drawn, so nearer occluders over it are pasted again too.
                _, (y0, y1, x0, x1), pix, m = obj
                if any(
                    bx0 < x1 and bx1 > x0 and by0 < y1 and by1 > y0
                    for bx0, by0, bx1, by1 in boxes_so_far
                ):
                    if draw:
                        img[y0:y1, x0:x1][m] = pix[m]
                    ids[y0:y1, x0:x1][m] = 0
                    boxes_so_far.append((x0, y0, x1, y1))
        if noise and draw:
            n = self._noise[self._frame_no % len(self._noise)]
            self._frame_no += 1
            cv2.add(img, n, dst=img)
            cv2.subtract(img, self._noise_bias, dst=img)
        rows, boxes = [], []
        for idx, uv, area in drawn:
            x1, y1 = np.clip(uv.min(axis=0), 0, [cam.width, cam.height])
            x2, y2 = np.clip(uv.max(axis=0), 0, [cam.width, cam.height])
            if x2 - x1 < 1 or y2 - y1 < 1:
                continue
            r0, r1 = int(y1), int(np.ceil(y2))
            c0, c1 = int(x1), int(np.ceil(x2))
            seen = int(np.count_nonzero(ids[r0:r1, c0:c1] == idx + 1))
            vis = min(1.0, seen / max(area, 1.0))
            rows.append(idx)
            boxes.append((x1, y1, x2, y2, vis))
        return RenderedFrame(
            img,
            np.asarray(rows, dtype=np.int32),
            np.asarray(boxes, dtype=np.float64).reshape(-1, 5),
        )

    def _shadow(self, img: Image, corners: FloatArray, sun: FloatArray) -> None:
        if sun[2] <= 0.05 or self.light.shadow >= 0.99:
            return
        ground = corners[:, :2] - corners[:, 2:3] * (sun[:2] / sun[2])
        hull = cv2.convexHull(ground.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        cam = self.to_cam(np.column_stack([hull, np.zeros(len(hull))]))
        if np.any(cam[:, 2] < NEAR):
            return
        uv = self._project_cam(cam)
        x0, y0 = np.floor(uv.min(axis=0)).astype(int)
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
        h, w = img.shape[:2]
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            return
        mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
        local = np.round((uv - [x0, y0]) * 16).astype(np.int32)
        cv2.fillConvexPoly(mask, local, 255, cv2.LINE_8, shift=4)
        cv2.copyTo(self.shadowed[y0:y1, x0:x1], mask, img[y0:y1, x0:x1])

    def _draw_box(
        self,
        img: Image,
        corners: FloatArray,
        heading: float,
        colour: tuple[int, int, int],
        glass: bool | str,
    ) -> None:
        c, s = np.cos(heading), np.sin(heading)
        normals = np.array([[0, 0, 1], [s, -c, 0], [-c, -s, 0], [-s, c, 0], [c, s, 0]])
        centres = corners[_FACE_IDX].mean(axis=1)
        visible = np.einsum("ij,ij->i", self._cam_pos - centres, normals) > 0
        lt = self.light
        k = lt.ambient + lt.diffuse * np.maximum(0.0, normals @ lt.sun())
        uv = self._project_cam(self.to_cam(corners))
        pts = np.round(uv * 16).astype(np.int32)
        for f in np.flatnonzero(visible):
            name = _FACES[f][1]
            is_glass = (glass is True and name != "top") or glass == name
            base = GLASS if is_glass else colour
            shade = tuple(int(min(255, b * k[f] * g)) for b, g in zip(base, lt.tint, strict=True))
            cv2.fillConvexPoly(img, pts[_FACE_IDX[f]], shade, cv2.LINE_AA, shift=4)

    def _draw_occluder(
        self, img: Image, ids: NDArray[np.uint16], occ: Occluder, mark: int = 0
    ) -> None:
        x, y = occ.xy
        trunk_h = occ.height if occ.kind == "pole" else occ.height * 0.45
        w = 0.18 if occ.kind == "pole" else 0.35
        corners = _box_corners(x, y, 0.0, w, w, 0.0, trunk_h, 0.0)
        cam = self.to_cam(corners)
        if np.any(cam[:, 2] < NEAR):
            return
        colour = (110, 110, 115) if occ.kind == "pole" else (40, 60, 90)
        self._draw_box(img, corners, 0.0, colour, False)
        uv = self._project_cam(cam)
        cv2.fillConvexPoly(
            ids, cv2.convexHull(np.round(uv * 16).astype(np.int32)), mark, cv2.LINE_8, shift=4
        )
        if occ.kind == "tree":
            ctr = np.array([[x, y, occ.height - occ.radius]])
            cc = self.to_cam(ctr)
            if cc[0, 2] < NEAR + occ.radius:
                return
            c = self._project_cam(cc)[0]
            r = self.camera.fx * occ.radius / cc[0, 2]
            if not (np.all(np.isfinite(c)) and r < 5000):
                return
            centre = (int(round(c[0])), int(round(c[1])))
            shade = self._shade((50, 120, 60), np.array([0.0, 0.0, 1.0]))
            cv2.ellipse(img, centre, (int(r), int(r * 0.9)), 0, 0, 360, shade, -1, cv2.LINE_AA)
            hi = tuple(min(255, int(v * 1.25)) for v in shade)
            cv2.circle(
                img,
                (centre[0] - int(r * 0.3), centre[1] - int(r * 0.3)),
                int(r * 0.45),
                hi,
                -1,
                cv2.LINE_AA,
            )
            cv2.ellipse(ids, centre, (int(r), int(r * 0.9)), 0, 0, 360, mark, -1)


def _clip_near(cam: FloatArray, near: float) -> FloatArray:
    """Sutherland-Hodgman clip of a camera-frame polygon ``(N, 3)`` to ``z >= near``."""
    out = []
    n = len(cam)
    for i in range(n):
        a, b = cam[i], cam[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            u = (near - a[2]) / (b[2] - a[2])
            out.append(a + u * (b - a))
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)
