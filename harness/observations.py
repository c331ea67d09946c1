"""A scenario's frames as every method sees them: fused ground points, made once per scenario.

From ``truth``: each camera's ground-truth boxes of vehicles at least ``min_visible`` visible,
plus Gaussian pixel noise. From ``video``: the committed ONNX detector (or ``model``) on the
scenario's videos (``stream`` ``sub``: the lower-resolution ones under ``<id>/sub/``, boxes
scaled back to the camera's calibrated size), optionally kept in a cache (``--det-cache``), and
scored against the truth boxes (vehicles at least half visible and ``min_box_px`` tall count;
the others are ignored).
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from vtwin.common.detection import TWIN_CLASSES, Detector, DetectorConfig
from vtwin.common.evaluation import DetectionScorer
from vtwin.common.fusion import ground_observations
from vtwin.common.messages import MessageError, decode_detections, encode
from vtwin.common.paths import PathMap
from vtwin.common.pipeline import FusionStage, camera_views
from vtwin.common.site import SiteConfig
from vtwin.harness.replay import DetectedFrame, detect_videos
from vtwin.models import default_model
from vtwin.twin.truth import BOX_NOISE_PX, MIN_VISIBLE, SOURCES, SUBSTREAM_DIR, ScenarioTruth

__all__ = ["STREAMS", "Observation", "ObservationSource", "cached_detections", "observations"]

STREAMS = ("main", "sub")  # a scenario's videos: <id>/<camera>.mp4, or <id>/sub/<camera>.mp4


@dataclass(frozen=True)
class ObservationSource:
    """Where observations come from: ``truth`` boxes with ``noise_px`` of noise (seeded by
    ``seed`` and the scenario's seed), or the detector ``model`` on the ``video``."""

    source: str = "truth"
    noise_px: float = BOX_NOISE_PX
    min_visible: float = MIN_VISIBLE
    seed: int = 0
    model: Path | None = None  # video: the ONNX detector (default: ours)
    det_cache: Path | None = None  # video: detector output kept per video and model
    stream: str = "main"  # video: the cameras' main streams, or their sub-streams

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source must be 'truth' or 'video', got {self.source!r}")
        if self.stream not in STREAMS:
            raise ValueError(f"stream must be 'main' or 'sub', got {self.stream!r}")

    def videos(self, scenario_dir: Path) -> Path:
        """The folder of a scenario's videos for this stream."""
        return scenario_dir / SUBSTREAM_DIR if self.stream == "sub" else scenario_dir


@dataclass(frozen=True)
class Observation:
    """One frame of a scenario as every method sees it: fused ground points, the cameras of
    each, and what making them cost (ms per stage)."""

    k: int
    t: float
    pts: np.ndarray
    seen_by: list[tuple[str, ...]]
    stage_ms: dict[str, float]


CACHE_FORMAT = 2  # 2: detections messages name their classes


def _cache_key(site: SiteConfig, videos: Path, model: Path, fps: float) -> str:
    """Changes when the model's bytes, any camera's video (size, mtime) or the frame rate do."""
    h = hashlib.sha256(f"{CACHE_FORMAT}|{fps}".encode())
    h.update(hashlib.sha256(model.read_bytes()).digest())
    for c in site.cameras:
        st = (videos / f"{c.id}.mp4").stat()
        h.update(f"|{c.id}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def cached_detections(
    site: SiteConfig,
    scenario_dir: Path,
    model: Path,
    fps: float,
    cache: Path,
    frames: int,
    stream: str = "main",
) -> Iterator[DetectedFrame]:
    """:func:`vtwin.harness.replay.detect_videos`, kept in ``cache`` per scenario, model and video
    (``--det-cache``): a second evaluation of the same videos with the same model (to compare
    trackers or thresholds) reads the detector's messages back instead of running it again.
    The first ``frames`` frames are detected and kept; the detection time reported is the one
    measured when the entry was made."""
    videos = ObservationSource("video", stream=stream).videos(scenario_dir)
    key = _cache_key(site, videos, model, fps)
    name = scenario_dir.name + ("" if stream == "main" else f"-{stream}")
    f = cache / f"{name}-{frames}-{key}.msgpack"
    if f.is_file():
        try:
            for k, t, ms, msgs in msgpack.unpackb(f.read_bytes()):
                dets = {cam: decode_detections(b) for cam, b in msgs.items()}
                yield DetectedFrame(int(k), float(t), dets, float(ms))
            return
        except (ValueError, TypeError, msgpack.UnpackException, MessageError) as e:
            raise ValueError(f"{f}: unreadable detection cache entry ({e}); delete it") from e
    det = Detector(model, DetectorConfig(threads=1))
    rows = []
    for fr in detect_videos(site, videos, det, fps):
        if fr.k >= frames:
            break
        rows.append([fr.k, fr.t, fr.detection_ms, {c: encode(m) for c, m in fr.detections.items()}])
        yield fr
    cache.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(msgpack.packb(rows))
    tmp.replace(f)  # whole entries only, even with several workers


def observations(
    site: SiteConfig,
    path_map: PathMap,
    info: dict[str, Any],
    truth: ScenarioTruth,
    scenario_dir: Path,
    src: ObservationSource,
    det_scorer: DetectionScorer | None = None,
    per_camera: dict[str, DetectionScorer] | None = None,
) -> Iterator[Observation]:
    """A scenario's frames from its source: noised truth boxes, or the detector on the videos
    (scored against the truth boxes into ``det_scorer``, and per camera into ``per_camera``
    when given)."""
    fusion = site.thresholds.fusion()
    if src.source == "video":
        model = src.model or default_model()
        frames: Iterator[DetectedFrame]
        if src.det_cache is not None:
            n = len(truth.frame_times)
            frames = cached_detections(
                site, scenario_dir, model, truth.fps, src.det_cache, n, src.stream
            )
        else:
            det = Detector(model, DetectorConfig(threads=1))
            frames = detect_videos(site, src.videos(scenario_dir), det, truth.fps)
        observer = FusionStage(site, path_map)
        for fr in frames:
            if fr.k >= len(truth.frame_times):
                return
            t0 = time.perf_counter()
            pts, seen_by = observer.observe(fr.detections)
            fusion_ms = (time.perf_counter() - t0) * 1e3
            scorers = [s for s in (det_scorer,) if s is not None]
            for ci, cam in enumerate(site.cameras):
                msg = fr.detections.get(cam.id)
                chosen = scorers + ([per_camera[cam.id]] if per_camera is not None else [])
                if msg is not None and chosen:
                    _, tb = truth.boxes(fr.k, ci)
                    b = msg.boxes
                    if msg.size != tuple(cam.image_size) and len(b):  # a sub-stream's boxes
                        b = b.copy()
                        b[:, [0, 2]] *= cam.image_size[0] / msg.size[0]
                        b[:, [1, 3]] *= cam.image_size[1] / msg.size[1]
                    for scorer in chosen:
                        scorer.add(
                            b[:, :4], b[:, 4], b[:, 5], tb[:, :4], np.zeros(len(tb)), tb[:, 4] < 0.5
                        )
            ms = {"detection": fr.detection_ms, "fusion": fusion_ms}
            yield Observation(fr.k, fr.t, pts, seen_by, ms)
        return
    views = camera_views(site)
    rng = np.random.default_rng(src.seed * 7919 + int(info.get("seed", 0)))
    cls_of = np.array([v.cls for v in truth.vehicles], dtype=np.float64)
    names = dict(enumerate(TWIN_CLASSES))
    for k, t in enumerate(truth.frame_times):
        t0 = time.perf_counter()
        boxes = []
        for ci in range(len(views)):
            vidx, cam_boxes = truth.boxes(k, ci)
            keep = cam_boxes[:, 4] >= src.min_visible
            noise = rng.normal(0.0, src.noise_px, (int(keep.sum()), 4))
            # A detector that names the twin's classes: score 1, the vehicle's class.
            cls = cls_of[vidx[keep]]
            boxes.append(np.column_stack([cam_boxes[keep, :4] + noise, np.ones(len(cls)), cls]))
        pts, seen_by = ground_observations(views, boxes, fusion, [names] * len(views))
        ms = {"fusion": (time.perf_counter() - t0) * 1e3}
        yield Observation(k, float(t), pts, seen_by, ms)
