"""``vtwin detector``: a camera -> ONNX detector -> ``vtwin/<site>/cam/<cam>/detections``.

One process serves one camera, or several (``--camera cam1,cam2`` or ``all``) with one model
session for all: each camera has its own reader thread and queue, and the inference loop takes
the oldest waiting frame of each camera in turn (as one batch, where the model's batch axis is
free). Fewer processes, less memory; the CPU per frame is the same (docs/pipeline.md).

A reader thread opens the source with OpenCV (a file, an RTSP URL or a device number; never a
shell) and puts frames into a queue of ``--queue`` frames that drops the *oldest* when
inference falls behind, so latency stays bounded; drops are counted and reported in status.
Files are replayed at their frame rate (``--replay-speed`` slows or speeds that up,
``--as-fast-as-possible`` drops nothing and waits for inference; ``--loop`` starts again at the
end), frame ``k`` stamped ``start + k / fps``; ``--start-at clock`` keeps every file's replay in
step with the wall clock (compose uses it: its detectors start one by one). Live sources are
stamped with the wall clock when grabbed. Each message also says when it was sent (``sent``,
the same clock), from which the tracker measures this host's clock against its own;
``--clock-offset-s`` and ``--clock-drift`` make this detector stamp as a host whose clock is
off would (fault drills: the tracker's correction can be seen working).

``--camera auto`` claims the first camera of the site that no other detector holds, through
liveliness tokens ``vtwin/<site>/alive/detector/<cam>/<instance>``; two detectors that claim
the same camera at once keep the one with the smaller instance id, the other moves on.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import zenoh

from vtwin.common.detection import Detections, Detector, DetectorConfig
from vtwin.common.messages import DetectionsMessage, StatusMessage, encode
from vtwin.common.site import SiteConfig
from vtwin.models import default_model, resolve_model
from vtwin.services.bus import (
    BoundedQueue,
    Heartbeat,
    Keys,
    StopFlag,
    ZenohOptions,
    add_site_argument,
    add_zenoh_arguments,
    instance_id,
    open_session,
)

__all__ = [
    "DetectorOptions",
    "LiveSource",
    "add_parser",
    "camera_model",
    "camera_source",
    "check_source",
    "claim_camera",
    "is_live",
    "run",
    "run_detector",
]

log = logging.getLogger("vtwin.detector")


@dataclass(frozen=True)
class DetectorOptions:
    site: Path
    camera: str  # a camera id of the site, several separated by commas, "all", or "auto"
    # One per camera, or one that may hold "{camera}"; none: each camera's ``source`` in the
    # site file.
    sources: tuple[str, ...]
    model: Path | None  # None: the camera's ``model`` in the site file, else ours
    zenoh: ZenohOptions
    realtime: bool = True
    loop: bool = False  # files: start again at the end (capture times keep increasing)
    replay_speed: float = 1.0  # files: multiple of real time; capture times stay the video's
    # Files: epoch of frame 0 (default: now), or CLOCK: in step with the wall clock (below).
    start_at: float | str | None = None
    fps: float | None = None  # override the source's frame rate
    threads: int = DetectorConfig.threads
    score: float = DetectorConfig.score_threshold
    queue: int = 2
    instance: str = ""
    status_period_s: float = 1.0
    clock_offset_s: float = 0.0  # fault drill: stamp as a host whose clock is this far ahead
    clock_drift: float = 0.0  # fault drill: ... and gains this many seconds a second


CLOCK = "clock"


@dataclass(frozen=True)
class HostClock:
    """This host's clock as the detector stamps with it: the wall clock, or for a fault drill
    the wall clock ``offset_s`` ahead, gaining ``drift`` seconds a second from ``since``."""

    offset_s: float = 0.0
    drift: float = 0.0
    since: float = 0.0

    def skew(self, wall: float) -> float:
        """How far this clock is ahead of the wall clock at wall time ``wall``."""
        return self.offset_s + self.drift * (wall - self.since)

    def now(self) -> float:
        wall = time.time()
        return wall + self.skew(wall)


def replay_start(
    start_at: float | str | None, fps: float, cap: cv2.VideoCapture | None, now: float
) -> tuple[float, int]:
    """Where a file replay starts: ``(start, first)``, frame ``seq`` stamped ``start + seq / fps``
    for ``seq`` from ``first``. With ``CLOCK`` the clip is on air since the Unix epoch, frame
    ``seq % frames`` at ``seq / fps``: every detector of a site, whenever it starts (compose
    starts containers one by one, restarts one that ended), joins the same instant of the
    scenario, so its cameras agree without a start time handed to each. ``cap`` is positioned
    at that frame."""
    if start_at != CLOCK:
        return (float(start_at) if start_at is not None else now), 0
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap is not None else 0
    if frames <= 0:
        raise ValueError("--start-at clock needs a video file with a known frame count")
    first = math.ceil(now * fps)
    assert cap is not None
    cap.set(cv2.CAP_PROP_POS_FRAMES, first % frames)
    return 0.0, first


def start_time(text: str) -> float | str:
    """``--start-at``'s value: an epoch time, or ``clock``."""
    if text.strip().lower() == CLOCK:
        return CLOCK
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: an epoch time in seconds, or 'clock'"
        ) from None


def is_live(source: str) -> bool:
    """A URL (RTSP, HTTP, ...) or a device number, rather than a recorded file."""
    return source.isdigit() or "://" in source


def _open_source(source: str) -> tuple[cv2.VideoCapture | None, bool]:
    """The capture of a file, or None for a live source (:class:`LiveSource` opens it), and
    whether it is a file (replayed) rather than a live stream."""
    if is_live(source):
        return None, False
    if not Path(source).is_file():
        raise ValueError(f"source {source!r}: file not found")
    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise ValueError(f"source {source!r}: OpenCV cannot open it")
    return cap, True


def check_source(source: str, fps: float | None = None) -> str | None:
    """What stops a source from being read (None: nothing): a file that is missing or of which
    OpenCV reads no frame, or, given the site's ``fps``, one recorded at another rate (the
    tracker ticks once a frame of the site: a 25 fps file into 20 fps ticks loses a frame in
    five). A live source is taken as given: a camera may come up later."""
    if is_live(source):
        return None
    if not Path(source).is_file():
        return "file not found"
    cap = cv2.VideoCapture(source)
    ok = cap.isOpened() and cap.read()[0]
    rate = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) if ok else 0.0
    cap.release()
    if not ok:
        return "OpenCV cannot read a frame of it"
    if fps is not None and rate > 0 and abs(rate - fps) > 0.01 * fps:
        return (
            f"recorded at {rate:g} fps, but the site's cameras run at {fps:g} (set the site "
            f"file's fps: {rate:g})"
        )
    return None


class LiveSource:
    """A live camera that comes back: opened on first use, and when a read fails (the stream
    server restarted, the network dropped), released and opened again after a growing pause
    (``backoff``, seconds, the last repeated) until ``stop``. ``state`` is ``up`` while frames
    arrive, else ``down``; ``reconnects`` counts the times it came back.

    Each frame is stamped with the wall clock when it is grabbed (a live source has no
    timeline of its own that other hosts share), never earlier than the frame before.
    """

    def __init__(
        self,
        source: str,
        stop: threading.Event | StopFlag,
        backoff: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0),
        timeout_ms: int = 3000,
        name: str = "",
    ) -> None:
        self.source = source
        self.stop = stop
        self.backoff = backoff
        self.timeout_ms = timeout_ms
        self.name = name or source
        self.state = "down"
        self.reconnects = 0
        self._cap: cv2.VideoCapture | None = None
        self._ever_up = False
        self._down_at = time.time()
        self._last_t = 0.0

    def _open(self) -> bool:
        if self.source.isdigit():
            cap = cv2.VideoCapture(int(self.source))
        else:
            params = [
                cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
                self.timeout_ms,
                cv2.CAP_PROP_READ_TIMEOUT_MSEC,
                self.timeout_ms,
            ]
            cap = cv2.VideoCapture(self.source, cv2.CAP_FFMPEG, params)
        if not cap.isOpened():
            cap.release()
            return False
        self._cap = cap
        return True

    def read(self) -> tuple[float, np.ndarray] | None:
        """The next frame and its capture time; None once ``stop`` is set."""
        attempt = 0
        while not self.stop.is_set():
            if self._cap is None:
                if not self._open():
                    pause = self.backoff[min(attempt, len(self.backoff) - 1)]
                    if attempt == 0:
                        log.warning(
                            "camera %s: cannot open %s; retrying (backoff up to %.0f s)",
                            self.name,
                            self.source,
                            self.backoff[-1],
                        )
                    attempt += 1
                    self.stop.wait(pause)
                    continue
            assert self._cap is not None
            ok, frame = self._cap.read()
            if not ok:
                self._cap.release()
                self._cap = None
                if self.state == "up":
                    self.state, self._down_at = "down", time.time()
                    log.warning("camera %s: stream %s lost; reconnecting", self.name, self.source)
                continue
            if self.state != "up":
                if self._ever_up:
                    self.reconnects += 1
                    log.info(
                        "camera %s: stream back after %.1f s",
                        self.name,
                        time.time() - self._down_at,
                    )
                self.state, self._ever_up = "up", True
            t = max(time.time(), self._last_t + 1e-6)
            self._last_t = t
            return t, frame
        return None

    def release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def claim_camera(
    session: zenoh.Session, keys: Keys, cameras: list[str], instance: str, settle_s: float = 0.3
) -> tuple[str, zenoh.LivelinessToken]:
    """Claim the first camera no other live detector holds; returns it and the held token."""
    from vtwin.services.bus import liveliness_names

    skip: set[str] = set()
    while True:
        held = {_cam_of(k) for k in liveliness_names(session, keys.alive("detector", "**"))}
        free = [c for c in cameras if c not in held and c not in skip]
        if not free:
            raise RuntimeError(f"every camera of the site is claimed ({', '.join(cameras)})")
        cam = free[0]
        token = session.liveliness().declare_token(keys.alive("detector", f"{cam}/{instance}"))
        time.sleep(settle_s)
        rivals = [
            k.rsplit("/", 1)[-1]
            for k in liveliness_names(session, keys.alive("detector", f"{cam}/*"))
        ]
        if min(rivals + [instance]) == instance:
            return cam, token
        token.undeclare()  # a rival with a smaller id wins this camera; try the next
        skip.add(cam)


def camera_source(site: SiteConfig, cam: str, pattern: str | None) -> str:
    """The source of ``cam``: ``pattern`` with ``{camera}`` filled in, else the site's
    ``source`` of that camera (a relative file path is relative to the site file)."""
    if pattern:
        return pattern.replace("{camera}", cam)
    src = site.camera(cam).source
    if not src:
        raise ValueError(f"camera {cam} has no source in the site file; pass --source")
    if src.isdigit() or "://" in src or Path(src).is_absolute():
        return src
    return str(site.base_dir / src)


def camera_model(site: SiteConfig, cam: str, override: Path | None) -> Path:
    """The detect model of ``cam``: ``override`` (``--model``), else the camera's ``model`` in
    the site file, else ours."""
    if override is not None:
        return resolve_model(override) or override
    named = resolve_model(site.camera(cam).model)
    return named or site.camera(cam).model_file(site.base_dir) or default_model()


def _cam_of(key: str) -> str:
    # vtwin/<site>/alive/detector/<cam>/<instance>
    parts = key.split("/")
    return parts[4] if len(parts) >= 6 else ""


class CameraFeed:
    """One camera of a detector process: its source, read by a thread of its own into a queue
    of ``queue`` frames that drops the oldest, its publishers and liveliness token, its
    counts. The process's inference loop takes frames from every feed it serves."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        cam: str,
        source: str,
        cap: cv2.VideoCapture | None,
        is_file: bool,
        token: zenoh.LivelinessToken,
        opts: DetectorOptions,
        stop: StopFlag,
        arrived: threading.Event,
    ) -> None:
        self.cam, self.source, self.cap, self.is_file, self.token = cam, source, cap, is_file, token
        self.pub = session.declare_publisher(
            keys.detections(cam),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self.status_pub = session.declare_publisher(keys.status_of("detector", cam))
        self.frames: BoundedQueue[tuple[int, float, np.ndarray]] = BoundedQueue(opts.queue)
        self.live = None if cap is not None else LiveSource(source, stop, name=cam)
        self.fps = opts.fps or (float(cap.get(cv2.CAP_PROP_FPS) or 0.0) if cap else 0.0) or 10.0
        self.start, self.first = (
            replay_start(opts.start_at, self.fps, cap, time.time()) if is_file else (time.time(), 0)
        )
        self.clock = HostClock(opts.clock_offset_s, opts.clock_drift, time.time())
        self.ended = threading.Event()
        self.read_error: list[str] = []
        self.published = 0
        self.infer_ms = 0.0
        self._opts, self._stop, self._arrived = opts, stop, arrived
        self.thread = threading.Thread(target=self._read, name=f"read-{cam}", daemon=True)

    def _put(self, item: tuple[int, float, np.ndarray]) -> None:
        self.frames.put(item)
        self._arrived.set()

    def _read(self) -> None:
        try:
            if self.live is not None:
                seq = 0
                while (got := self.live.read()) is not None:
                    self._put((seq, got[0] + self.clock.skew(got[0]), got[1]))
                    seq += 1
            else:
                self._read_file()
        except Exception as e:  # a broken decoder or stream: report it, end this camera only
            self.read_error.append(f"{type(e).__name__}: {e}")
        finally:
            if self.live is not None:
                self.live.release()
            self.ended.set()
            self._arrived.set()

    def _read_file(self) -> None:
        cap, opts, stop, is_file = self.cap, self._opts, self._stop, self.is_file
        assert cap is not None
        seq, fps = self.first, self.fps
        while not stop.is_set():
            if is_file and opts.realtime:
                wait = self.start + seq / (fps * opts.replay_speed) - time.time()
                if wait > 0 and stop.wait(wait):
                    break
            ok, frame = cap.read()
            if not ok and is_file and opts.loop and seq > self.first:
                cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, frame = cap.read()
            if not ok:
                break
            # The video's time; a drill's skewed clock shifts it as it would a live camera's
            # stamps (the replay itself stays paced by the wall clock).
            now = time.time()
            t = (self.start + seq / fps if is_file else now) + self.clock.skew(now)
            self._put((seq, t, frame))
            seq += 1
            if is_file and not opts.realtime:
                # Evaluation replay: never drop, wait for inference to catch up.
                while len(self.frames) >= opts.queue and not stop.is_set():
                    time.sleep(0.001)

    @property
    def done(self) -> bool:
        return self.ended.is_set() and not len(self.frames)

    def publish(self, seq: int, t: float, frame: np.ndarray, found: Detections, ms: float) -> None:
        """One frame's detections; ``ms`` what its inference cost (smoothed for status)."""
        self.infer_ms = 0.9 * self.infer_ms + 0.1 * ms if self.published else ms
        h, w = frame.shape[:2]
        msg = DetectionsMessage(
            cam=self.cam,
            seq=seq,
            t=t,
            size=(w, h),
            boxes=found.rows(),
            sent=self.clock.now(),
            classes=found.class_names(),
        )
        self.pub.put(encode(msg))
        self.published += 1

    def put_status(self, instance: str, serving: int) -> None:
        f = self.frames
        self.status_pub.put(
            encode(
                StatusMessage(
                    t=time.time(),
                    service="detector",
                    instance=instance,
                    cams={self.cam: "up" if self.live is None else self.live.state},
                    counts={
                        "reconnects": 0 if self.live is None else self.live.reconnects,
                        "frames": f.put_count,
                        "dropped": f.dropped,
                        "queued": len(f),
                        "queue_high": f.high_water,
                        "published": self.published,
                        "infer_us": int(self.infer_ms * 1000),
                        "cameras_in_process": serving,
                    },
                )
            )
        )

    def close(self, instance: str, serving: int) -> None:
        """After the inference loop: the final counts, then the camera released."""
        self.thread.join(timeout=2.0)
        self.put_status(instance, serving)
        if self.cap is not None:
            self.cap.release()
        if self.read_error:
            log.error("camera %s: source %s failed: %s", self.cam, self.source, self.read_error[0])
        log.info(
            "camera %s: %d frames read, %d published, %d dropped (inference behind)",
            self.cam,
            self.frames.put_count,
            self.published,
            self.frames.dropped,
        )
        self.token.undeclare()


def _cameras(opts: DetectorOptions, site: SiteConfig) -> list[str]:
    """The cameras ``--camera`` names (one, several separated by commas, ``all``), or
    ``["auto"]``; ValueError for one the site lacks, a repeat, or sources that do not fit."""
    cams = [c.id for c in site.cameras]
    if opts.camera == "auto":
        wanted = ["auto"]
    elif opts.camera == "all":
        wanted = cams
    else:
        wanted = [c.strip() for c in opts.camera.split(",") if c.strip()]
    unknown = [c for c in wanted if c not in cams and c != "auto"]
    if unknown or not wanted:
        raise ValueError(
            f"{opts.site}: no camera {', '.join(map(repr, unknown)) or repr(opts.camera)}; "
            f"the site has {', '.join(cams)}"
        )
    if len(set(wanted)) != len(wanted) or ("auto" in wanted and len(wanted) > 1):
        raise ValueError(f"--camera {opts.camera!r}: each camera once, and auto alone")
    n = len(opts.sources)
    if n > 1 and n != len(wanted):
        raise ValueError(
            f"{n} --source for {len(wanted)} camera(s) ({', '.join(wanted)}): give one per "
            "camera, or one holding {camera}"
        )
    if n == 1 and len(wanted) > 1 and "{camera}" not in opts.sources[0]:
        raise ValueError(
            f"one --source for {len(wanted)} cameras: it must hold {{camera}}, or give one "
            "per camera"
        )
    return wanted


def _source_of(opts: DetectorOptions, site: SiteConfig, wanted: list[str], cam: str) -> str:
    pattern = (
        opts.sources[wanted.index(cam) if len(opts.sources) > 1 else 0] if opts.sources else None
    )
    return camera_source(site, cam, pattern)


def run_detector(opts: DetectorOptions, stop: StopFlag | None = None) -> int:
    """Run until every source ends or ``stop``; returns the exit status (1 if a source failed).

    One process serves one camera or several (``--camera cam1,cam2``): a reader thread per
    camera and one inference loop that takes the oldest waiting frame of each, run together
    as one batch where the model takes a batch (:meth:`Detector.detect_many`)."""
    stop = stop or StopFlag()
    # One thread for OpenCV's resizing, as for onnxruntime: several detectors share the cores.
    cv2.setNumThreads(1)
    site = SiteConfig.load(opts.site)
    cams = [c.id for c in site.cameras]
    if not opts.replay_speed > 0:
        raise ValueError(f"--replay-speed must be > 0, got {opts.replay_speed}")
    if not (math.isfinite(opts.clock_offset_s) and math.isfinite(opts.clock_drift)):
        raise ValueError("--clock-offset-s and --clock-drift must be finite numbers")
    if opts.start_at == CLOCK and (opts.replay_speed != 1.0 or not opts.realtime):
        raise ValueError(
            "--start-at clock plays in real time: no --replay-speed or "
            "--as-fast-as-possible with it"
        )
    wanted = _cameras(opts, site)
    auto = wanted == ["auto"]
    config = DetectorConfig(threads=opts.threads, score_threshold=opts.score)
    # Every model this detector may run (whichever camera it claims), loaded once, before it
    # joins the network: a bad model fails first.
    models = {c: camera_model(site, c, opts.model) for c in (cams if auto else wanted)}
    loaded = {m: Detector(m, config) for m in set(models.values())}
    opened: dict[str, tuple[str, cv2.VideoCapture | None, bool]] = {}
    for cam in [] if auto else wanted:
        source = _source_of(opts, site, wanted, cam)
        opened[cam] = (source, *_open_source(source))  # a bad source fails before joining
    instance = opts.instance or instance_id()
    keys = Keys(site.site)
    arrived = threading.Event()
    feeds: list[CameraFeed] = []
    with open_session(opts.zenoh) as session:
        if auto:
            cam, token = claim_camera(session, keys, cams, instance)
            try:
                source = _source_of(opts, site, [cam], cam)
                opened[cam] = (source, *_open_source(source))
            except ValueError:
                token.undeclare()
                raise
            tokens = {cam: token}
        else:
            tokens = {
                c: session.liveliness().declare_token(keys.alive("detector", f"{c}/{instance}"))
                for c in wanted
            }
        for cam, (source, cap, is_file) in opened.items():
            log.info("camera %s: source %s, model %s", cam, source, models[cam].name)
            feed = CameraFeed(
                session, keys, cam, source, cap, is_file, tokens[cam], opts, stop, arrived
            )
            feeds.append(feed)
        for feed in feeds:
            feed.thread.start()
        last_status = 0.0
        heartbeat = Heartbeat()
        while not stop.is_set():
            heartbeat.beat()
            arrived.clear()
            batch = [(f, item) for f in feeds if (item := f.frames.get(timeout=0)) is not None]
            if batch:
                _detect(batch, {f.cam: loaded[models[f.cam]] for f, _ in batch})
            elif all(f.done for f in feeds):
                break
            else:
                arrived.wait(0.1)
            if time.time() - last_status >= opts.status_period_s:
                last_status = time.time()  # a live camera waiting for its stream says so too
                for f in feeds:
                    f.put_status(instance, len(feeds))
        stop.set()
        for f in feeds:
            f.close(instance, len(feeds))
        return 1 if any(f.read_error for f in feeds) else 0


def _detect(
    batch: list[tuple[CameraFeed, tuple[int, float, np.ndarray]]], det_of: dict[str, Detector]
) -> None:
    """One frame from each of several cameras: detected (together, per model, where the model
    takes a batch) and published."""
    by_model: dict[int, list[tuple[CameraFeed, tuple[int, float, np.ndarray]]]] = {}
    for f, item in batch:
        by_model.setdefault(id(det_of[f.cam]), []).append((f, item))
    for group in by_model.values():
        det = det_of[group[0][0].cam]
        t0 = time.perf_counter()
        found = det.detect_many([item[2] for _, item in group])
        ms = (time.perf_counter() - t0) * 1e3 / len(group)
        for (f, (seq, t, frame)), d in zip(group, found, strict=True):
            f.publish(seq, t, frame, d, ms)


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "detector", help="one camera (or several in one process): frames -> detections on the bus"
    )
    d = DetectorOptions
    add_site_argument(p)
    p.add_argument(
        "--camera",
        default=os.environ.get("VTWIN_CAMERA", "auto"),
        help="camera id of the site, several separated by commas or 'all' (one process serves "
        "them, one model session), or 'auto' to claim a free one ($VTWIN_CAMERA)",
    )
    p.add_argument(
        "--source",
        action="append",
        default=None,
        help="video file, RTSP URL or device number; '{camera}' is replaced by the camera id; "
        "repeat it to give each of several cameras its own, in --camera's order "
        "($VTWIN_SOURCE; default: each camera's source in the site file)",
    )
    p.add_argument(
        "--model",
        type=Path,
        default=os.environ.get("VTWIN_MODEL") or None,
        help="ONNX detect model: a file (ours or a YOLO11/YOLOv8 export), or 'vtwin' / "
        "'vtwin-int8' for the shipped float / INT8 one, 'vtwin-lite' / 'vtwin-lite-int8' for "
        "its cheaper lite version ($VTWIN_MODEL; default: the camera's model in the site file, "
        "else vtwin)",
    )
    p.add_argument(
        "--as-fast-as-possible",
        action="store_true",
        help="replay files without real-time pacing and without dropping frames",
    )
    p.add_argument(
        "--start-at",
        type=start_time,
        default=start_time(os.environ["VTWIN_START_AT"])
        if os.environ.get("VTWIN_START_AT")
        else d.start_at,
        help="files: epoch time of frame 0 (default: now), or 'clock': in step with the wall "
        "clock, so detectors started at different moments show the same instant; with --loop "
        "they keep playing in step ($VTWIN_START_AT)",
    )
    p.add_argument("--fps", type=float, default=d.fps, help="override the source's frame rate")
    p.add_argument(
        "--replay-speed",
        type=float,
        default=d.replay_speed,
        help="files: play at this multiple of real time (capture times stay the video's)",
    )
    p.add_argument(
        "--loop", action="store_true", help="files: start again at the end (soak runs, kiosks)"
    )
    p.add_argument("--threads", type=int, default=d.threads, help="onnxruntime intra-op threads")
    p.add_argument("--score", type=float, default=d.score, help="detection score threshold")
    p.add_argument(
        "--queue", type=int, default=d.queue, help="frames buffered before the oldest drop"
    )
    p.add_argument(
        "--clock-offset-s",
        type=float,
        default=d.clock_offset_s,
        help="fault drill: stamp frames as a host whose clock is this many seconds ahead "
        "(negative: behind); the tracker measures and corrects it",
    )
    p.add_argument(
        "--clock-drift",
        type=float,
        default=d.clock_drift,
        help="fault drill: ... and whose clock gains this many seconds a second",
    )
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    stop = StopFlag().install()
    opts = DetectorOptions(
        site=args.site,
        camera=args.camera,
        sources=tuple(
            args.source or ([os.environ["VTWIN_SOURCE"]] if os.environ.get("VTWIN_SOURCE") else [])
        ),
        model=args.model,
        zenoh=ZenohOptions.from_args(args),
        realtime=not args.as_fast_as_possible,
        replay_speed=args.replay_speed,
        loop=args.loop,
        start_at=args.start_at,
        fps=args.fps,
        threads=args.threads,
        score=args.score,
        queue=args.queue,
        clock_offset_s=args.clock_offset_s,
        clock_drift=args.clock_drift,
    )
    return run_detector(opts, stop)
