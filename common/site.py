"""Site configuration: cameras and their calibration, zones, the paths file, thresholds.

A site file is YAML. Every key is checked: an unknown key, a wrong type or an out-of-range value
raises :class:`SiteConfigError` naming the file and the key path (``cameras[2].pose.pitch_deg``).
Every field has a default, a description and bounds, declared once on the dataclasses below.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, Union, get_args, get_origin, get_type_hints

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from vtwin.common.calibration import GroundFrame
from vtwin.common.collision import CollisionConfig
from vtwin.common.conflicts import JunctionRules, StopLine, rules_from_hand
from vtwin.common.fusion import FusionConfig
from vtwin.common.geometry import PinholeCamera, camera_centre
from vtwin.common.paths import PathMap
from vtwin.common.prediction import PredictionConfig
from vtwin.common.risk import AlarmRule, RiskConfig
from vtwin.common.rules import RulesError, SiteRules
from vtwin.common.tracking import TrackerConfig

__all__ = [
    "DEFAULT_FPS",
    "CameraConfig",
    "CameraPose",
    "GroundConfig",
    "Intrinsics",
    "SiteConfig",
    "SiteConfigError",
    "Thresholds",
    "ZoneConfig",
]

FloatArray = NDArray[np.float64]
C = TypeVar("C")
DEFAULT_FPS = 20.0  # a site's frame rate unless its file says (the twin renders at 20 fps)
# Thresholds older site files gave in ticks, read as seconds at the file's fps.
TICK_KEYS = {"history_k": "history_step_s", "accel_ticks": "accel_s", "alarm_hold": "alarm_hold_s"}


class SiteConfigError(ValueError):
    """A site file that cannot be used; the message names the file and the key."""


def _f(
    default: Any,
    description: str,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
) -> Any:
    meta = {"description": description, "lo": lo, "hi": hi, "lo_open": lo_open}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class Thresholds:
    """Algorithm thresholds, metres and seconds (paper symbols in brackets). The defaults are
    those of the stages' own configs (:class:`TrackerConfig`, :class:`PredictionConfig`,
    :class:`CollisionConfig`), so a site that sets nothing runs as the bare stages do. The
    stages count some in ticks; the site file says seconds, so a site's cameras at another
    frame rate (``SiteConfig.fps``) keep the same method: :meth:`prediction` and
    :meth:`alarm` convert at the rate given (at 20 fps, the stages' own tick counts)."""

    d_path: float = _f(
        PredictionConfig.d_path, "path association radius [D_path], m", 0, 50, lo_open=True
    )
    d_trk: float = _f(TrackerConfig.d_trk, "tracking gate [D_trk], m", 0, 50, lo_open=True)
    d: float = _f(CollisionConfig.d, "collision distance [D], m", 0, 50, lo_open=True)
    dt: float = _f(CollisionConfig.dt, "collision time tolerance [dt], s", 0, 10)
    horizon_s: float = _f(
        PredictionConfig.horizon_s, "prediction horizon [T], s", 0, 30, lo_open=True
    )
    n_future: int = _f(PredictionConfig.n_future, "future points per hypothesis [N]", 2, 1000)
    history_l: int = _f(PredictionConfig.history_l, "retained history samples [L]", 1, 100)
    history_step_s: float = _f(
        PredictionConfig.history_k / DEFAULT_FPS,
        "time between retained samples [K / fps], s (at least one tick)",
        0,
        10,
    )
    alarm_p: float = _f(0.85, "probability at which a risk is an alarm", 0, 1)
    alarm_hold_s: float = _f(
        0.0, "how long after its first tick a pair's p must stay >= alarm_p to alarm, s", 0, 60
    )
    max_missed_s: float = _f(
        TrackerConfig.max_missed_s, "how long a track coasts without detections, s", 0, 10
    )
    min_hits: int = _f(TrackerConfig.min_hits, "detections before a track is confirmed", 1, 50)
    accel_s: float = _f(
        PredictionConfig.accel_ticks / DEFAULT_FPS,
        "history the forecast's acceleration is fitted over, s (at least the samples' window; "
        "0: none)",
        0,
        60,
    )
    ground_depth_m: float = _f(
        FusionConfig.depth_m,
        "box bottom-centre to vehicle centre on the ground, m (a car's; vans and buses by their "
        "class where the detector names it)",
        0,
        10,
    )
    min_box_px: float = _f(14.0, "boxes less tall than this are ignored (far field), px", 0, 500)
    ground_along_m: float = _f(
        FusionConfig.along_m,
        "a camera's ground point error along its viewing ray (one sd), m: fusion merges two "
        f"cameras' points within {FusionConfig.gate:g} sd",
        0,
        20,
        lo_open=True,
    )
    ground_across_m: float = _f(
        FusionConfig.across_m,
        "a camera's ground point error across its viewing ray (one sd), m",
        0,
        20,
        lo_open=True,
    )

    ground_roof_m: float = _f(
        FusionConfig.roof_m,
        "a vehicle's roof above the road, m: a box cut only by the image's bottom border is "
        "placed from its top edge (0: such boxes are dropped)",
        0,
        10,
    )

    def fusion(self) -> FusionConfig:
        """Settings for :func:`vtwin.common.fusion.ground_observations`."""
        return FusionConfig(
            depth_m=self.ground_depth_m,
            min_box_px=self.min_box_px,
            along_m=self.ground_along_m,
            across_m=self.ground_across_m,
            roof_m=self.ground_roof_m,
        )

    def tracker(self) -> TrackerConfig:
        """Settings for :class:`vtwin.common.tracking.Tracker`."""
        return TrackerConfig(
            d_trk=self.d_trk, max_missed_s=self.max_missed_s, min_hits=self.min_hits
        )

    def history_k(self, fps: float) -> int:
        """``history_step_s`` in ticks at ``fps`` frames a second [K], at least 1."""
        return max(1, round(self.history_step_s * fps))

    def prediction(self, fps: float) -> PredictionConfig:
        """Settings for :class:`vtwin.common.prediction.Predictor` on cameras at ``fps``
        frames a second (the predictor counts ticks; the site file says seconds): ``accel_s``
        is at least :attr:`PredictionConfig.min_accel_ticks`, or 0 (none)."""
        cfg = PredictionConfig(
            d_path=self.d_path,
            history_l=self.history_l,
            history_k=self.history_k(fps),
            horizon_s=self.horizon_s,
            n_future=self.n_future,
            accel_ticks=0,
        )
        if self.accel_s == 0:
            return cfg
        ticks = max(round(self.accel_s * fps), cfg.min_accel_ticks)
        return dataclasses.replace(cfg, accel_ticks=ticks)

    def alarm(self, fps: float) -> AlarmRule:
        """The alarm rule (:class:`vtwin.common.risk.AlarmRule`) at ``fps``: ``alarm_p`` held
        for ``1 + alarm_hold_s * fps`` consecutive ticks."""
        return AlarmRule(self.alarm_p, 1 + round(self.alarm_hold_s * fps))

    def risk(self) -> RiskConfig:
        """Settings for :class:`vtwin.common.risk.RiskModel` (the expectation model)."""
        return RiskConfig()

    def collision(self) -> CollisionConfig:
        """Settings for :func:`vtwin.common.collision.assess_collisions`."""
        return CollisionConfig(d=self.d, dt=self.dt)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels."""

    fx: float = _f(1000.0, "focal length x, px", 0, 1e6, lo_open=True)
    fy: float = _f(1000.0, "focal length y, px", 0, 1e6, lo_open=True)
    cx: float = _f(640.0, "principal point x, px", -1e5, 1e5)
    cy: float = _f(360.0, "principal point y, px", -1e5, 1e5)


@dataclass(frozen=True)
class CameraPose:
    """Camera centre and orientation in the site frame."""

    position: list[float] = _f([0.0, 0.0, 10.0], "camera centre [x, y, z], m")
    yaw_deg: float = _f(0.0, "optical axis heading, degrees CCW from +x", -360, 360)
    pitch_deg: float = _f(45.0, "tilt below the horizon, degrees", 0, 90, lo_open=True)
    roll_deg: float = _f(0.0, "roll about the optical axis, degrees", -180, 180)


@dataclass(frozen=True)
class CameraConfig:
    """One camera: ``homography`` (image px -> ground m), ``intrinsics`` + ``pose``, or all three
    when they agree (the twin writes all three)."""

    id: str = _f("", "camera id, unique in the site")
    source: str = _f(
        "", "video file, RTSP URL or device index (a camera's sub-stream is cheapest: see Headroom)"
    )
    image_size: list[int] = _f([1280, 720], "[width, height] in pixels")
    homography: list[list[float]] | None = _f(None, "3x3 image->ground homography")
    intrinsics: Intrinsics | None = _f(None, "pinhole intrinsics")
    pose: CameraPose | None = _f(None, "camera pose")
    model: str = _f(
        "",
        "ONNX detect model for this camera, relative to the site file, or vtwin / vtwin-int8 "
        "/ vtwin-lite / vtwin-lite-int8 (default: --model)",
    )

    def model_file(self, base_dir: Path) -> Path | None:
        """This camera's detect model, resolved against the site file's folder; None: unset."""
        if not self.model:
            return None
        path = Path(self.model)
        return path if path.is_absolute() else base_dir / path

    def pinhole(self) -> PinholeCamera | None:
        """The pinhole model, when intrinsics and pose are given."""
        if self.intrinsics is None or self.pose is None:
            return None
        i, p = self.intrinsics, self.pose
        return PinholeCamera(
            fx=i.fx,
            fy=i.fy,
            cx=i.cx,
            cy=i.cy,
            position=(p.position[0], p.position[1], p.position[2]),
            yaw_deg=p.yaw_deg,
            pitch_deg=p.pitch_deg,
            roll_deg=p.roll_deg,
            width=self.image_size[0],
            height=self.image_size[1],
        )

    def centre(self) -> tuple[float, float, float] | None:
        """Where the camera is, metres, z above the road: its pose's position, or else what
        its homography gives (:func:`vtwin.common.geometry.camera_centre`; None where
        nothing does)."""
        model = self.pinhole()
        if model is not None:
            return model.position
        return camera_centre(self.image_to_world(), self.image_size[0], self.image_size[1])

    def image_to_world(self) -> FloatArray:
        """3x3 homography from pixels to ground-plane metres."""
        if self.homography is not None:
            return np.asarray(self.homography, dtype=np.float64)
        model = self.pinhole()
        assert model is not None  # guaranteed by the site validators
        return model.image_to_world()


@dataclass(frozen=True)
class GroundConfig:
    """How the site frame sits on the Earth: ``local`` (no reference), ``utm`` (metres east and
    north of ``origin`` = [easting, northing] in ``zone``) or ``latlon`` (a tangent plane at
    ``origin`` = [latitude, longitude]). ``vtwin calibrate`` writes it; cameras of one site
    share it."""

    kind: str = _f("local", "local, utm or latlon")
    origin: list[float] = _f([0.0, 0.0], "[easting, northing] (utm) or [lat, lon] (latlon)")
    zone: str = _f("", "UTM zone and hemisphere, e.g. 32N (utm)")

    def frame(self) -> GroundFrame:
        """The frame as :mod:`vtwin.common.calibration` converts coordinates with it."""
        return GroundFrame(self.kind, (self.origin[0], self.origin[1]), self.zone)


@dataclass(frozen=True)
class ZoneConfig:
    """A named ground-plane region; collisions are published per zone."""

    id: str = _f("", "zone id, unique in the site")
    polygon: list[list[float]] = _f([], "[[x, y], ...] metres, >= 3 vertices")

    def contains(self, xy: ArrayLike) -> NDArray[np.bool_]:
        """Point-in-polygon (even-odd rule) for ``(M, 2)`` points."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        poly = np.asarray(self.polygon, dtype=np.float64)
        x, y = pts[:, 0:1], pts[:, 1:2]
        x1, y1 = poly[:, 0], poly[:, 1]
        x2, y2 = np.roll(x1, -1), np.roll(y1, -1)
        crosses = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xi = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside = np.sum(crosses & (x < xi), axis=1) % 2 == 1
        return np.asarray(inside, dtype=bool)


@dataclass(frozen=True)
class GiveWayConfig:
    """One path that gives way to others where they meet (cross or merge)."""

    path: str = _f("", "the path that gives way (an id of the path map)")
    to: list[str] = _f([], "the paths it gives way to")


@dataclass(frozen=True)
class StopLineConfig:
    """Where a path stops when it must: ``at`` a ground point or ``s`` an arc length; ``tls``
    and ``link`` name its letter in a signal feed."""

    path: str = _f("", "the path (an id of the path map)")
    at: list[float] | None = _f(None, "[x, y] of the stop line on the ground, m")
    s: float | None = _f(None, "or: the stop line's arc length along the path, m", -1e4, 1e4)
    tls: str = _f("", "traffic light of the signal feed (vtwin/<site>/signal/<tls>)")
    link: int | None = _f(None, "index of this path's letter in the light's state", 0, 1000)


@dataclass(frozen=True)
class JunctionConfig:
    """A junction's rules of the road written by hand (a real site has no network to derive
    them from): conflict points come from the path map's geometry, who gives way from here."""

    id: str = _f("junction", "junction id, unique in the site")
    give_way: list[GiveWayConfig] = _f([], "who gives way to whom where their paths meet")
    stop_lines: list[StopLineConfig] = _f([], "stop lines and signal links")

    def rules(self) -> JunctionRules:
        """The junction as :func:`vtwin.common.conflicts.rules_from_hand` takes it."""
        yields: dict[str, list[str]] = {}
        for g in self.give_way:
            yields.setdefault(g.path, []).extend(g.to)
        lines = [
            StopLine(
                ln.path,
                (ln.at[0], ln.at[1]) if ln.at is not None else None,
                ln.s,
                ln.tls or None,
                ln.link,
            )
            for ln in self.stop_lines
        ]
        return JunctionRules(self.id, yields, tuple(lines))


@dataclass(frozen=True)
class SiteConfig:
    """A whole site."""

    site: str = _f("default", "site name, used in the Zenoh key space")
    fps: float = _f(
        DEFAULT_FPS,
        "the cameras' frame rate, frames/s: the tracker ticks once a frame, and thresholds "
        "in seconds are counted in its ticks",
        1,
        240,
    )
    paths: str = _f("paths.json", "paths file, relative to the site file")
    cameras: list[CameraConfig] = _f([], "cameras")
    zones: list[ZoneConfig] = _f([], "zones")
    ground: GroundConfig | None = _f(None, "the site frame's place on the Earth (optional)")
    junctions: list[JunctionConfig] = _f(
        [],
        "rules of the road written by hand (instead of those in the path map): who gives way, "
        "stop lines, signal links",
    )
    thresholds: Thresholds = field(
        default_factory=Thresholds, metadata={"description": "algorithm thresholds"}
    )
    base_dir: Path = field(default=Path("."), compare=False, metadata={"internal": True})
    where: str = field(default="<site>", compare=False, metadata={"internal": True})

    @property
    def paths_file(self) -> Path:
        """The paths file, resolved against the site file's folder."""
        return self.base_dir / self.paths

    def camera(self, cam_id: str) -> CameraConfig:
        """The camera with this id, or ``KeyError``."""
        for cam in self.cameras:
            if cam.id == cam_id:
                return cam
        raise KeyError(cam_id)

    def rules(self, path_map: PathMap) -> SiteRules:
        """The rules of the road along ``path_map``: the site file's ``junctions`` where it has
        any (conflict points from the paths' geometry, the map's turn counts kept), else the
        path map's own (derived from a twin's network, or none)."""
        if not self.junctions:
            return path_map.rules
        try:
            return rules_from_hand(path_map, [j.rules() for j in self.junctions])
        except RulesError as exc:
            raise SiteConfigError(f"{self.where}: junctions: {exc}") from None

    def zone_of(self, xy: ArrayLike, default: str = "site") -> str:
        """Id of the first zone containing the point, else ``default``."""
        for z in self.zones:
            if z.contains(xy)[0]:
                return z.id
        return default

    @classmethod
    def from_dict(cls, doc: Any, where: str = "<site>", base_dir: Path | None = None) -> SiteConfig:
        """Parse and validate; errors name ``where`` and the key."""
        site = _parse(cls, _from_ticks(doc, where), where, "")
        for check in _SITE_CHECKS:
            check(site, where)
        return dataclasses.replace(site, base_dir=base_dir or Path("."), where=where)

    @classmethod
    def load(cls, file: str | Path) -> SiteConfig:
        """Read a site YAML file."""
        path = Path(file)
        try:
            text = path.read_text()
        except OSError as exc:
            raise SiteConfigError(f"{path}: cannot read site file: {exc.strerror}") from None
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            raise SiteConfigError(f"{path}: not valid YAML{where}: {problem}") from None
        return cls.from_dict(doc, str(path), path.parent)

    def to_dict(self) -> dict[str, Any]:
        """Plain data for YAML, omitting unset calibration."""
        out: dict[str, Any] = _unparse(self)
        return out

    def save(self, file: str | Path) -> None:
        """Write the site as YAML."""
        Path(file).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))


# ---- generic strict parser over the dataclasses above ------------------------------------------


def _err(where: str, key: str, problem: str) -> SiteConfigError:
    return SiteConfigError(f"{where}: {key or '<top level>'}: {problem}")


def _from_ticks(doc: Any, where: str) -> Any:
    """An older site file's tick-counted thresholds (:data:`TICK_KEYS`) as the seconds they
    meant at the file's ``fps``; anything else is left to the parser to judge."""
    if not isinstance(doc, Mapping) or not isinstance(doc.get("thresholds"), Mapping):
        return doc
    thr = dict(doc["thresholds"])
    if not any(k in thr for k in TICK_KEYS):
        return doc
    meta = {f.name: f.metadata for f in dataclasses.fields(SiteConfig)}
    fps = _value(float, doc.get("fps", DEFAULT_FPS), where, "fps", meta["fps"])
    for old, new in TICK_KEYS.items():
        if old not in thr:
            continue
        ticks = thr.pop(old)
        key = f"thresholds.{old}"
        if new in thr:
            raise _err(where, key, f"give {old} (ticks, as older files did) or {new}, not both")
        least = 0 if old == "accel_ticks" else 1
        if isinstance(ticks, bool) or not isinstance(ticks, int) or ticks < least:
            raise _err(where, key, f"must be an integer >= {least} (ticks), got {ticks!r}")
        thr[new] = (ticks - 1 if old == "alarm_hold" else ticks) / fps
    return {**doc, "thresholds": thr}


def _parse(cls: type[C], doc: Any, where: str, key: str) -> C:
    if doc is None:
        doc = {}
    if not isinstance(doc, Mapping):
        raise _err(where, key, f"must be a mapping, got {type(doc).__name__}")
    hints = get_type_hints(cls)
    all_fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    fields = {f.name: f for f in all_fields if not f.metadata.get("internal")}
    unknown = [k for k in doc if k not in fields]
    if unknown:
        raise _err(
            where,
            f"{key}.{unknown[0]}" if key else str(unknown[0]),
            f"unknown key (known: {', '.join(fields)})",
        )
    values = {}
    for name, value in doc.items():
        sub = f"{key}.{name}" if key else name
        values[name] = _value(hints[name], value, where, sub, fields[name].metadata)
    return cls(**values)


def _value(tp: Any, v: Any, where: str, key: str, meta: Mapping[str, Any]) -> Any:
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if v is None:
            return None
        return _value(args[0], v, where, key, meta)
    if dataclasses.is_dataclass(tp):
        return _parse(tp, v, where, key)  # type: ignore[arg-type]
    if origin is list:
        if not isinstance(v, list):
            raise _err(where, key, f"must be a list, got {type(v).__name__}")
        (inner,) = get_args(tp)
        return [_value(inner, x, where, f"{key}[{k}]", {}) for k, x in enumerate(v)]
    if tp is str:
        if not isinstance(v, str | int) or isinstance(v, bool):
            raise _err(where, key, f"must be a string, got {type(v).__name__}")
        return str(v)
    if tp in (int, float):
        if (
            isinstance(v, bool)
            or not isinstance(v, int | float)
            or (tp is int and not isinstance(v, int))
        ):
            raise _err(
                where, key, f"must be {'an integer' if tp is int else 'a number'}, got {v!r}"
            )
        if not np.isfinite(v):
            raise _err(where, key, f"must be finite, got {v!r}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None and (v < lo or (meta.get("lo_open") and v == lo)):
            raise _err(
                where, key, f"must be {'>' if meta.get('lo_open') else '>='} {lo}, got {v!r}"
            )
        if hi is not None and v > hi:
            raise _err(where, key, f"must be <= {hi}, got {v!r}")
        return tp(v)
    raise TypeError(f"unsupported config type {tp!r}")  # pragma: no cover


def _unparse(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out = {}
        for f in dataclasses.fields(obj):
            if f.metadata.get("internal"):
                continue
            v = getattr(obj, f.name)
            if v is not None and not (v == "" and f.default == ""):
                out[f.name] = _unparse(v)
        return out
    if isinstance(obj, list | tuple):
        return [_unparse(x) for x in obj]
    return obj


# ---- cross-field checks, one small named validator each -----------------------------------------


def _unique_camera_ids(site: SiteConfig, where: str) -> None:
    ids = [c.id for c in site.cameras]
    for k, cid in enumerate(ids):
        if not cid:
            raise _err(where, f"cameras[{k}].id", "must be set")
        if cid in ids[:k]:
            raise _err(where, f"cameras[{k}].id", f"duplicate camera id {cid!r}")


def _camera_calibration(site: SiteConfig, where: str) -> None:
    for k, cam in enumerate(site.cameras):
        has_h = cam.homography is not None
        has_model = cam.intrinsics is not None and cam.pose is not None
        if (cam.intrinsics is None) != (cam.pose is None):
            raise _err(where, f"cameras[{k}]", "'intrinsics' and 'pose' go together")
        if not (has_h or has_model):
            raise _err(
                where, f"cameras[{k}]", "give either 'homography' or both 'intrinsics' and 'pose'"
            )
        if has_h:
            h = np.asarray(cam.homography, dtype=np.float64) if _is_3x3(cam.homography) else None
            if h is None:
                raise _err(where, f"cameras[{k}].homography", "must be a 3x3 list of numbers")
            if abs(np.linalg.det(h)) < 1e-12:
                raise _err(where, f"cameras[{k}].homography", "is singular")
            model = cam.pinhole()
            if model is not None and not _same_homography(h, model.image_to_world()):
                raise _err(
                    where,
                    f"cameras[{k}].homography",
                    "disagrees with the camera's intrinsics and pose",
                )
        if cam.pose is not None and len(cam.pose.position) != 3:
            raise _err(where, f"cameras[{k}].pose.position", "must be [x, y, z]")
        if len(cam.image_size) != 2 or min(cam.image_size) < 1:
            raise _err(where, f"cameras[{k}].image_size", "must be [width, height], both >= 1")


def _same_homography(a: FloatArray, b: FloatArray) -> bool:
    an, bn = a / np.linalg.norm(a), b / np.linalg.norm(b)
    if np.sum(an * bn) < 0:
        bn = -bn
    return bool(np.allclose(an, bn, atol=1e-6))


def _is_3x3(h: Any) -> bool:
    return (
        isinstance(h, list) and len(h) == 3 and all(isinstance(r, list) and len(r) == 3 for r in h)
    )


def _ids_set_and_unique(ids: list[str], key: str, where: str) -> None:
    """Each of ``ids`` (of the list at ``key``) non-empty and used once."""
    for k, i in enumerate(ids):
        if not i or i in ids[:k]:
            raise _err(where, f"{key}[{k}].id", f"must be set and unique, got {i!r}")


def _zones_valid(site: SiteConfig, where: str) -> None:
    _ids_set_and_unique([z.id for z in site.zones], "zones", where)
    for k, z in enumerate(site.zones):
        if len(z.polygon) < 3 or any(len(p) != 2 for p in z.polygon):
            raise _err(where, f"zones[{k}].polygon", "must hold >= 3 [x, y] vertices")


def _ground_valid(site: SiteConfig, where: str) -> None:
    g = site.ground
    if g is None:
        return
    if g.kind not in ("local", "utm", "latlon"):
        raise _err(where, "ground.kind", f"must be local, utm or latlon, got {g.kind!r}")
    if len(g.origin) != 2:
        raise _err(where, "ground.origin", "must be [x, y]")
    if g.kind == "latlon" and not (-90 <= g.origin[0] <= 90 and -180 <= g.origin[1] <= 180):
        raise _err(where, "ground.origin", f"must be [lat, lon] in degrees, got {g.origin}")


def _junctions_valid(site: SiteConfig, where: str) -> None:
    _ids_set_and_unique([jn.id for jn in site.junctions], "junctions", where)
    for k, jn in enumerate(site.junctions):
        for i, g in enumerate(jn.give_way):
            if not g.path or not g.to:
                raise _err(where, f"junctions[{k}].give_way[{i}]", "needs 'path' and 'to'")
        for i, ln in enumerate(jn.stop_lines):
            key = f"junctions[{k}].stop_lines[{i}]"
            if not ln.path:
                raise _err(where, f"{key}.path", "must be set")
            if (ln.at is None) == (ln.s is None):
                raise _err(where, key, "give either 'at' ([x, y]) or 's' (arc length)")
            if ln.at is not None and len(ln.at) != 2:
                raise _err(where, f"{key}.at", "must be [x, y]")
            if bool(ln.tls) != (ln.link is not None):
                raise _err(where, key, "'tls' and 'link' go together")


def _site_name(site: SiteConfig, where: str) -> None:
    if not site.site or any(c in site.site for c in "/*$?# "):
        raise _err(where, "site", f"must be a non-empty key-safe name, got {site.site!r}")


_SITE_CHECKS = (
    _site_name,
    _unique_camera_ids,
    _camera_calibration,
    _zones_valid,
    _ground_valid,
    _junctions_valid,
)
