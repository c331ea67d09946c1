"""Ground truth of a scenario: poses, footprints, camera boxes, collisions; compact and exact.

Stored as ``truth.msgpack``: columnar little-endian arrays (no timestamps, no float printing), so
the same seed gives the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import msgpack
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "BOX_NOISE_PX",
    "MIN_VISIBLE",
    "SOURCES",
    "SUBSTREAM_DIR",
    "CollisionEvent",
    "ScenarioTruth",
    "VehicleInfo",
    "contact_radius",
    "footprint",
    "footprints_overlap",
    "overlap_point",
]

FloatArray = NDArray[np.float64]
TRUTH_VERSION = 1
# Standard deviation of the Gaussian noise put on truth boxes where they stand in for a
# detector's (path building and evaluation from truth), pixels per box edge.
BOX_NOISE_PX = 2.0
# A vehicle at least this visible (share of its box not hidden) in a camera counts as seen.
MIN_VISIBLE = 0.3
# What the twin's tools observe a scenario from: truth boxes with noise, or the detector on
# the rendered video.
SOURCES = ("truth", "video")
# Where a suite made with --substream keeps each scenario's sub-streams: <id>/sub/<camera>.mp4.
SUBSTREAM_DIR = "sub"


@dataclass(frozen=True)
class VehicleInfo:
    """A vehicle's identity and body: SUMO id, type, class index, size (m), route, colour."""

    vid: str
    vtype: str
    cls: int
    length: float
    width: float
    height: float
    route: tuple[str, ...]
    color: tuple[int, int, int]
    scripted: bool = False


@dataclass(frozen=True)
class CollisionEvent:
    """First contact of a pair: time (s), vehicle ids (sorted), contact point (m), source."""

    t: float
    ids: tuple[str, str]
    at: tuple[float, float]
    reported_by_sumo: bool


@dataclass
class ScenarioTruth:
    """Everything that happened in one scenario, frame by frame.

    Poses are columnar over all (frame, vehicle) rows: ``pose_frame``, ``pose_vehicle`` index into
    ``frame_times`` and ``vehicles``; ``pose`` rows are ``x, y, heading, speed`` of the centre.
    Boxes are columnar over (frame, vehicle, camera) rows: ``box`` rows are
    ``x1, y1, x2, y2, visible_fraction`` in pixels of that camera.
    """

    fps: float
    frame_times: FloatArray
    vehicles: list[VehicleInfo]
    pose_frame: NDArray[np.int32]
    pose_vehicle: NDArray[np.int32]
    pose: FloatArray
    cameras: list[str] = field(default_factory=list)
    box_frame: NDArray[np.int32] = field(default_factory=lambda: np.zeros(0, np.int32))
    box_vehicle: NDArray[np.int32] = field(default_factory=lambda: np.zeros(0, np.int32))
    box_camera: NDArray[np.int32] = field(default_factory=lambda: np.zeros(0, np.int32))
    box: FloatArray = field(default_factory=lambda: np.zeros((0, 5)))
    collisions: list[CollisionEvent] = field(default_factory=list)
    # Per traffic light, its state string (one letter per link index) at every frame.
    signals: dict[str, list[str]] = field(default_factory=dict)

    def frame_at(self, t: float) -> int:
        """The index of the first frame at or after scenario time ``t`` (clipped to the
        scenario)."""
        k = int(np.searchsorted(self.frame_times, t))
        return min(max(k, 0), len(self.frame_times) - 1)

    def signal_changes(self) -> list[tuple[float, str, str, float | None]]:
        """``(seconds from frame 0, traffic light, state, seconds to its next change or None)``
        at frame 0 and at every frame where a light's state changes, in time order."""
        rows: list[tuple[float, str, str, float | None]] = []
        for tls, states in sorted(self.signals.items()):
            keep = [k for k in range(len(states)) if k == 0 or states[k] != states[k - 1]]
            for i, k in enumerate(keep):
                nxt = (keep[i + 1] - k) / self.fps if i + 1 < len(keep) else None
                rows.append((k / self.fps, tls, states[k], nxt))
        return sorted(rows, key=lambda r: (r[0], r[1]))

    def frame(self, k: int) -> tuple[NDArray[np.int32], FloatArray]:
        """Vehicle indices and pose rows at frame ``k``."""
        sel = self.pose_frame == k
        return self.pose_vehicle[sel], self.pose[sel]

    def render_rows(
        self, k: int
    ) -> list[tuple[int, str, tuple[int, int, int], float, float, float, float, float, float]]:
        """Frame ``k`` as :meth:`vtwin.twin.render.CameraRenderer.render` takes it: per vehicle
        ``(index, type, colour, x, y, heading, length, width, height)``."""
        vidx, pose = self.frame(k)
        rows = []
        for v, p in zip(vidx, pose, strict=True):
            info = self.vehicles[int(v)]
            rows.append(
                (
                    int(v),
                    info.vtype,
                    info.color,
                    float(p[0]),
                    float(p[1]),
                    float(p[2]),
                    info.length,
                    info.width,
                    info.height,
                )
            )
        return rows

    def boxes(self, k: int, cam: int) -> tuple[NDArray[np.int32], FloatArray]:
        """Vehicle indices and box rows seen by camera index ``cam`` at frame ``k``."""
        sel = (self.box_frame == k) & (self.box_camera == cam)
        return self.box_vehicle[sel], self.box[sel]

    def to_bytes(self) -> bytes:
        def arr(a: NDArray[Any], dtype: str) -> bytes:
            return np.ascontiguousarray(a, dtype=dtype).tobytes()

        doc = {
            "v": TRUTH_VERSION,
            "fps": self.fps,
            "frame_times": arr(self.frame_times, "<f8"),
            "vehicles": [
                [
                    v.vid,
                    v.vtype,
                    v.cls,
                    v.length,
                    v.width,
                    v.height,
                    list(v.route),
                    list(v.color),
                    v.scripted,
                ]
                for v in self.vehicles
            ],
            "pose_frame": arr(self.pose_frame, "<i4"),
            "pose_vehicle": arr(self.pose_vehicle, "<i4"),
            "pose": arr(self.pose, "<f8"),
            "cameras": self.cameras,
            "box_frame": arr(self.box_frame, "<i4"),
            "box_vehicle": arr(self.box_vehicle, "<i4"),
            "box_camera": arr(self.box_camera, "<i4"),
            "box": arr(self.box, "<f4"),
            "collisions": [
                [c.t, list(c.ids), list(c.at), c.reported_by_sumo] for c in self.collisions
            ],
            "signals": {k: list(v) for k, v in sorted(self.signals.items())},
        }
        return bytes(msgpack.packb(doc, use_bin_type=True))

    def save(self, file: Path) -> None:
        Path(file).write_bytes(self.to_bytes())

    @classmethod
    def load(cls, file: Path) -> ScenarioTruth:
        d = msgpack.unpackb(Path(file).read_bytes(), raw=False)
        if d.get("v") != TRUTH_VERSION:
            raise ValueError(f"{file}: unsupported truth version {d.get('v')!r}")

        def arr(key: str, dtype: str, cols: int = 0) -> NDArray[Any]:
            a = np.frombuffer(d[key], dtype=dtype).astype(dtype[1:] if dtype[0] == "<" else dtype)
            return a.reshape(-1, cols) if cols else a

        return cls(
            fps=d["fps"],
            frame_times=arr("frame_times", "<f8").astype(np.float64),
            vehicles=[
                VehicleInfo(
                    v[0],
                    v[1],
                    v[2],
                    v[3],
                    v[4],
                    v[5],
                    tuple(v[6]),
                    (v[7][0], v[7][1], v[7][2]),
                    v[8],
                )
                for v in d["vehicles"]
            ],
            pose_frame=arr("pose_frame", "<i4").astype(np.int32),
            pose_vehicle=arr("pose_vehicle", "<i4").astype(np.int32),
            pose=arr("pose", "<f8", 4).astype(np.float64),
            cameras=list(d["cameras"]),
            box_frame=arr("box_frame", "<i4").astype(np.int32),
            box_vehicle=arr("box_vehicle", "<i4").astype(np.int32),
            box_camera=arr("box_camera", "<i4").astype(np.int32),
            box=arr("box", "<f4", 5).astype(np.float64),
            collisions=[
                CollisionEvent(c[0], (c[1][0], c[1][1]), (c[2][0], c[2][1]), c[3])
                for c in d["collisions"]
            ],
            signals={k: list(v) for k, v in d.get("signals", {}).items()},
        )


def contact_radius(a: VehicleInfo, b: VehicleInfo) -> float:
    """Centre distance at which two vehicles count as touching in a time-to-collision test:
    the mean of their lengths and widths."""
    return (a.length + a.width + b.length + b.width) / 4


def footprint(x: float, y: float, heading: float, length: float, width: float) -> FloatArray:
    """Corners ``(4, 2)`` of a vehicle's footprint, counter-clockwise."""
    c, s = np.cos(heading), np.sin(heading)
    f = np.array([c, s]) * length / 2
    r = np.array([s, -c]) * width / 2
    ctr = np.array([x, y])
    return np.stack([ctr + f - r, ctr - f - r, ctr - f + r, ctr + f + r]).astype(np.float64)


def footprints_overlap(a: FloatArray, b: FloatArray) -> bool:
    """Separating-axis test for two convex quadrilaterals ``(4, 2)``."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return False
    return True


def overlap_point(a: FloatArray, b: FloatArray) -> tuple[float, float]:
    """Centroid of the overlap of two footprints (the contact point)."""
    area, poly = cv2.intersectConvexConvex(a.astype(np.float32), b.astype(np.float32))
    if area > 0 and poly is not None and len(poly):
        p = poly.reshape(-1, 2).astype(np.float64).mean(axis=0)
    else:
        p = 0.5 * (a.mean(axis=0) + b.mean(axis=0))
    return float(p[0]), float(p[1])
