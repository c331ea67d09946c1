"""Where the cameras go and which routes become paths, for our town or any SUMO network.

A *zone* is a junction (or a cluster of junctions, such as a roundabout's ring) with a camera
over it. A *manoeuvre* is one way through a zone: the edge that enters it, the edges inside it,
the edge that leaves it. Manoeuvres are the routes that become path maps.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from vtwin.common.geometry import PinholeCamera
from vtwin.common.site import (
    DEFAULT_FPS,
    CameraConfig,
    CameraPose,
    Intrinsics,
    SiteConfig,
    ZoneConfig,
)
from vtwin.twin.network import Network

__all__ = [
    "CameraSpec",
    "Manoeuvre",
    "TwinLayout",
    "Zone",
    "auto_zones",
    "default_zones",
    "manoeuvres",
    "aim_for_resolution",
    "place_cameras",
    "zone_at",
]


@dataclass(frozen=True)
class Zone:
    """A camera zone: centre (m), radius (m), the junctions inside."""

    id: str
    center: tuple[float, float]
    radius: float
    nodes: tuple[str, ...]

    def contains(self, xy: tuple[float, float]) -> bool:
        return math.hypot(xy[0] - self.center[0], xy[1] - self.center[1]) <= self.radius


@dataclass(frozen=True)
class Manoeuvre:
    """One way through a zone; ``id`` is ``zone:in_edge>out_edge``."""

    id: str
    zone: str
    edges: tuple[str, ...]


@dataclass(frozen=True)
class CameraSpec:
    """A camera's id, the zone it watches and its pinhole model."""

    id: str
    zone: str
    model: PinholeCamera


def default_zones(net: Network) -> list[Zone]:
    """The four zones of our town (see :func:`vtwin.twin.network.build_default_network`)."""
    spec = [
        ("A", (0.0, 0.0), 30.0),  # signalised crossroads
        ("B", (150.0, 0.0), 30.0),  # priority T-junction
        ("C", (150.0, 150.0), 34.0),  # roundabout
        ("D", (0.0, 150.0), 30.0),  # curved merge
    ]
    return [_zone(net, zid, c, r) for zid, c, r in spec]


def zone_at(net: Network, zid: str, center: tuple[float, float], radius: float) -> Zone:
    """A zone around ``center`` holding the junctions within ``radius``."""
    return _zone(net, zid, center, radius)


def _zone(net: Network, zid: str, center: tuple[float, float], radius: float) -> Zone:
    nodes = tuple(
        sorted(
            j.id
            for j in net.junctions.values()
            if j.type != "dead_end" and math.dist(j.xy, center) <= radius
        )
    )
    return Zone(zid, center, radius, nodes)


def auto_zones(net: Network, n: int, radius: float = 30.0, min_gap: float = 60.0) -> list[Zone]:
    """The ``n`` busiest junctions (most connections through them), at least ``min_gap`` apart
    (fewer where the network has fewer such junctions).

    Junctions within ``radius`` of a chosen one join its zone (a roundabout becomes one zone).
    """
    through: dict[str, int] = {}
    for c in net.connections:
        node = net.edges[c.from_edge].to_node
        through[node] = through.get(node, 0) + 1
    ranked = sorted(
        (j for j in net.junctions.values() if j.type != "dead_end" and through.get(j.id, 0) > 1),
        key=lambda j: (-through.get(j.id, 0), j.xy[0], j.xy[1], j.id),
    )
    chosen: list[Zone] = []
    for j in ranked:
        if len(chosen) >= n:
            break
        if all(math.dist(j.xy, z.center) >= min_gap for z in chosen):
            chosen.append(_zone(net, f"Z{len(chosen) + 1}", j.xy, radius))
    if not chosen:
        raise ValueError(f"{net.file}: no junction with traffic through it to watch")
    # Fewer junctions than cameras: place_cameras puts the rest round the chosen ones.
    return chosen


def manoeuvres(net: Network, zone: Zone) -> list[Manoeuvre]:
    """Every way through ``zone``: enter on one edge, follow edges inside, leave on another."""
    inside = set(zone.nodes)
    out: list[Manoeuvre] = []
    entries = sorted(
        e.id for e in net.edges.values() if e.to_node in inside and e.from_node not in inside
    )
    for entry in entries:
        stack: list[tuple[str, ...]] = [(entry,)]
        while stack:
            route = stack.pop()
            for nxt in net.successors(route[-1]):
                edge = net.edges[nxt]
                if nxt in route:
                    continue
                if edge.to_node in inside:
                    if len(route) < 8:
                        stack.append((*route, nxt))
                    continue
                if edge.to_node == net.edges[entry].from_node:
                    continue  # a U-turn back where it came from
                out.append(Manoeuvre(f"{zone.id}:{entry}>{nxt}", zone.id, (*route, nxt)))
    return sorted(out, key=lambda m: m.id)


def place_cameras(
    zones: list[Zone],
    net: Network,
    n_cameras: int | None = None,
    width: int = 1280,
    height: int = 720,
    distance: float = 36.0,
    height_m: float = 32.0,
    hfov_deg: float = 90.0,
    min_px_per_m: float | None = None,
) -> list[CameraSpec]:
    """Oblique cameras behind their zones, looking over them towards the town centre.

    Looking inwards makes each view's far field reach towards its neighbours, so neighbouring
    views overlap a little; the pole stands between the zone's arms (see :func:`_camera_yaw`).
    32 m up, 36 m back and a 90 degree lens put the zone centre in the image centre and keep
    about 25 m of the arms on the camera's side in view (from 25 m up and 28 m back, the
    roundabout's side arms were seen too late: 42% of its collisions warned on the twin).
    With more cameras than zones, camera ``k`` watches zone ``k % len(zones)`` from a
    direction turned further round for each extra camera.

    ``min_px_per_m``: aim each camera steeply enough that the ground its top image row sees
    has at least this resolution (pixels per metre across the view, ``fx / slant range``);
    the far field beyond, where vehicles are too small to detect, is left out of the view.
    None keeps the pitch that puts the zone centre in the image centre.
    """
    lo, hi = net.bounds()
    mid = (lo + hi) / 2
    n = len(zones) if n_cameras is None else n_cameras
    if n < 1:
        raise ValueError(f"n_cameras must be >= 1, got {n_cameras!r}")
    lanes = cKDTree(np.vstack([ln.shape for e in net.edges.values() for ln in e.lanes]))
    rounds = -(-n // len(zones))
    out = []
    fx = (width / 2) / math.tan(math.radians(hfov_deg / 2))
    for k in range(n):
        z = zones[k % len(zones)]
        yaw = _camera_yaw(z, mid, distance, lanes, (k // len(zones)) * 360.0 / rounds)
        back = np.array([math.cos(math.radians(yaw)), math.sin(math.radians(yaw))])
        pos = np.asarray(z.center) - distance * back
        pitch = math.degrees(math.atan2(height_m, distance))
        if min_px_per_m is not None:
            pitch = max(pitch, aim_for_resolution(min_px_per_m, fx, height / 2, height_m))
        model = PinholeCamera(
            fx=fx,
            fy=fx,
            cx=width / 2,
            cy=height / 2,
            position=(float(pos[0]), float(pos[1]), height_m),
            yaw_deg=float(yaw % 360.0),
            pitch_deg=float(pitch),
            width=width,
            height=height,
        )
        out.append(CameraSpec(f"cam{k + 1}", z.id, model))
    return out


def aim_for_resolution(px_per_m: float, fx: float, cy: float, height_m: float) -> float:
    """The pitch (degrees below the horizon) at which a camera ``height_m`` up, with focal
    length ``fx`` and ``cy`` pixels above its principal point, sees the ground at its top row
    with ``px_per_m`` pixels per metre; that row's depression is ``asin(px_per_m h / fx)``."""
    if not 0 < px_per_m * height_m < fx:
        limit = fx / height_m
        raise ValueError(
            f"min_px_per_m {px_per_m!r}: from {height_m} m up only below {limit:.1f} is reachable"
        )
    top = math.degrees(math.asin(px_per_m * height_m / fx))
    return top + math.degrees(math.atan(cy / fx))


def _camera_yaw(
    zone: Zone, town_centre: np.ndarray, distance: float, lanes: cKDTree, turn: float
) -> float:
    """Viewing direction for a zone's camera: its pole stands between the arms, as far from any
    lane as a 15 m clearance asks (a camera above an arm cannot see what drives under it), and
    among such places, one looking towards the town centre (plus ``turn`` degrees)."""
    d = town_centre - np.asarray(zone.center)
    inward = math.degrees(math.atan2(d[1], d[0])) if np.hypot(*d) > 1.0 else 45.0
    best, best_score = inward, -np.inf
    for yaw in np.arange(0.0, 360.0, 7.5):
        back = np.array([math.cos(math.radians(yaw)), math.sin(math.radians(yaw))])
        pos = np.asarray(zone.center) - distance * back
        clearance = min(float(lanes.query(pos)[0]), 15.0)
        facing = math.cos(math.radians(yaw - inward - turn))
        score = clearance + 2.0 * facing
        if score > best_score:
            best, best_score = float(yaw), score
    return best


@dataclass(frozen=True)
class TwinLayout:
    """Everything the twin knows about a site beyond ``site.yaml``: net, zones, manoeuvres."""

    net_file: str
    zones: tuple[Zone, ...]
    cameras: tuple[CameraSpec, ...]
    manoeuvres: tuple[Manoeuvre, ...]

    def site_config(self, name: str = "twin", fps: float = DEFAULT_FPS) -> SiteConfig:
        """The ``common/site.py`` view: cameras (at ``fps``) with model and derived
        homography, zones."""
        cams = []
        for c in self.cameras:
            m = c.model
            cams.append(
                CameraConfig(
                    id=c.id,
                    source=f"{c.id}.mp4",
                    image_size=[m.width, m.height],
                    homography=np.round(m.image_to_world(), 10).tolist(),
                    intrinsics=Intrinsics(fx=m.fx, fy=m.fy, cx=m.cx, cy=m.cy),
                    pose=CameraPose(
                        position=list(m.position),
                        yaw_deg=m.yaw_deg,
                        pitch_deg=m.pitch_deg,
                        roll_deg=m.roll_deg,
                    ),
                )
            )
        zones = []
        for z in self.zones:
            a = np.linspace(0, 2 * np.pi, 17)[:-1]
            poly = np.stack(
                [z.center[0] + z.radius * np.cos(a), z.center[1] + z.radius * np.sin(a)], axis=1
            )
            zones.append(ZoneConfig(id=z.id, polygon=np.round(poly, 3).tolist()))
        return SiteConfig(site=name, fps=fps, paths="paths.json", cameras=cams, zones=zones)

    def to_dict(self) -> dict[str, Any]:
        return {
            "net": self.net_file,
            "zones": [asdict(z) for z in self.zones],
            "cameras": [
                {"id": c.id, "zone": c.zone, "model": asdict(c.model)} for c in self.cameras
            ],
            "manoeuvres": [asdict(m) for m in self.manoeuvres],
        }

    def save(self, file: Path) -> None:
        file.write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, file: Path) -> TwinLayout:
        d = json.loads(Path(file).read_text())
        return cls(
            net_file=d["net"],
            zones=tuple(
                Zone(z["id"], tuple(z["center"]), z["radius"], tuple(z["nodes"]))
                for z in d["zones"]
            ),
            cameras=tuple(
                CameraSpec(
                    c["id"],
                    c["zone"],
                    PinholeCamera(**{**c["model"], "position": tuple(c["model"]["position"])}),
                )
                for c in d["cameras"]
            ),
            manoeuvres=tuple(
                Manoeuvre(m["id"], m["zone"], tuple(m["edges"])) for m in d["manoeuvres"]
            ),
        )
