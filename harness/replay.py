"""The distributed pipeline's stages, run in one process over a scenario's videos.

Frame ``k`` of every camera is detected with the same :class:`vtwin.common.detection.Detector`,
stamped ``start + k / fps`` as the detector service stamps file replays, fused and tracked by
:class:`vtwin.common.pipeline.FusionStage` and assessed by
:class:`vtwin.common.pipeline.CollisionStage` after a msgpack round trip of the tracks message,
exactly as the tracker and collision services do. With no frame dropped or late, the distributed
run gives the same messages; ``vtwin eval --from video`` and the equivalence test use this."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from vtwin.common.collision import CollisionRisk
from vtwin.common.detection import Detector
from vtwin.common.messages import (
    CollisionMessage,
    DetectionsMessage,
    TracksMessage,
    decode_detections,
    decode_tracks,
    encode,
)
from vtwin.common.paths import PathMap
from vtwin.common.pipeline import CollisionStage, FusionStage, TickResult
from vtwin.common.site import SiteConfig
from vtwin.services.signals import timeline

__all__ = ["DetectedFrame", "ReplayFrame", "detect_videos", "replay_videos"]


@dataclass(frozen=True)
class ReplayFrame:
    k: int
    t: float
    detections: dict[str, DetectionsMessage]
    tracks: TracksMessage
    tick: TickResult
    collisions: list[CollisionMessage]
    risks: list[CollisionRisk]
    stage_ms: dict[str, float]


@dataclass(frozen=True)
class DetectedFrame:
    """Frame ``k`` of every camera that still had one, detected and through the wire format."""

    k: int
    t: float
    detections: dict[str, DetectionsMessage]
    detection_ms: float


def detect_videos(
    site: SiteConfig, scenario_dir: Path, detector: Detector, fps: float, start: float = 0.0
) -> Iterator[DetectedFrame]:
    """Every frame of ``scenario_dir/<camera>.mp4`` detected, stamped ``start + k / fps``."""
    caps = {}
    for c in site.cameras:
        f = scenario_dir / f"{c.id}.mp4"
        if not f.is_file():
            raise ValueError(f"{scenario_dir}: no video for camera {c.id} ({f.name})")
        caps[c.id] = cv2.VideoCapture(str(f))
    try:
        k = 0
        while True:
            t = start + k / fps
            frames: dict[str, DetectionsMessage] = {}
            t0 = time.perf_counter()
            for cam, cap in caps.items():
                ok, img = cap.read()
                if not ok:
                    continue
                d = detector(np.asarray(img, dtype=np.uint8))
                h, w = img.shape[:2]
                frames[cam] = DetectionsMessage(
                    cam=cam,
                    seq=k,
                    t=t,
                    size=(w, h),
                    boxes=d.rows(),
                    classes=d.class_names(),
                )
            if not frames:
                return
            ms = (time.perf_counter() - t0) * 1e3
            # Through the wire format, as between the services.
            frames = {c: decode_detections(encode(m)) for c, m in frames.items()}
            yield DetectedFrame(k, t, frames, ms)
            k += 1
    finally:
        for cap in caps.values():
            cap.release()


def replay_videos(
    site: SiteConfig,
    path_map: PathMap,
    scenario_dir: Path,
    detector: Detector,
    fps: float,
    start: float = 0.0,
    fusion: FusionStage | None = None,
) -> Iterator[ReplayFrame]:
    """Every frame of ``scenario_dir/<camera>.mp4`` through detection, fusion and collision,
    with the site's rules (its own or its path map's) and, where the scenario has them, its
    signal states stamped as ``vtwin signals`` stamps them (the collision service gets the
    same). ``fusion``: the stage to run (default: a new one of the site), for a caller that
    looks into it afterwards."""
    fusion = fusion or FusionStage(site, path_map)
    collision = CollisionStage.for_site(site, path_map)
    truth = scenario_dir / "truth.msgpack"
    if truth.is_file():
        for sig in timeline(truth, start):
            collision.set_signal(sig.tls, sig.state, sig.t)
    for fr in detect_videos(site, scenario_dir, detector, fps, start):
        t1 = time.perf_counter()
        tracks, tick = fusion.step(fr.t, fr.detections)
        t2 = time.perf_counter()
        received = decode_tracks(encode(tracks))
        out, risks = collision.step(received)
        t3 = time.perf_counter()
        stage_ms = {
            "detection": fr.detection_ms,
            "fusion_tracking_prediction": (t2 - t1) * 1e3,
            "collision": (t3 - t2) * 1e3,
        }
        tick = replace(tick, risks=risks)
        yield ReplayFrame(fr.k, fr.t, fr.detections, received, tick, out, risks, stage_ms)
