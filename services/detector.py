"""``vtwin detector``: one camera -> ONNX detector -> ``vtwin/<site>/cam/<cam>/detections``.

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

from vtwin.common.detection import Detector, DetectorConfig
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
    camera: str  # a camera id of the site, or "auto"
    source: str | None  # may hold "{camera}"; None: the camera's ``source`` in the site file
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


def check_source(source: str) -> str | None:
    """What stops a source from being read (None: nothing): a file that is missing or of which
    OpenCV reads no frame. A live source is taken as given: a camera may come up later."""
    if is_live(source):
        return None
    if not Path(source).is_file():
        return "file not found"
    cap = cv2.VideoCapture(source)
    ok = cap.isOpened() and cap.read()[0]
    cap.release()
    return None if ok else "OpenCV cannot read a frame of it"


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


def run_detector(opts: DetectorOptions, stop: StopFlag | None = None) -> int:
    """Run until the source ends or ``stop``; returns the exit status."""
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
    if opts.camera != "auto" and opts.camera not in cams:
        raise ValueError(f"{opts.site}: no camera {opts.camera!r}; the site has {', '.join(cams)}")
    config = DetectorConfig(threads=opts.threads, score_threshold=opts.score)
    # Every model this detector may run (whichever camera it claims), loaded once, before it
    # joins the network: a bad model fails first.
    wanted = [opts.camera] if opts.camera != "auto" else cams
    loaded = {m: Detector(m, config) for m in {camera_model(site, c, opts.model) for c in wanted}}
    if opts.camera != "auto":
        model = camera_model(site, opts.camera, opts.model)
        det = loaded[model]
        source = camera_source(site, opts.camera, opts.source)
        cap, is_file = _open_source(source)  # a bad source fails before joining the network
    instance = opts.instance or instance_id()
    keys = Keys(site.site)
    with open_session(opts.zenoh) as session:
        if opts.camera == "auto":
            cam, token = claim_camera(session, keys, cams, instance)
            try:
                model = camera_model(site, cam, opts.model)
                det = loaded[model]
                source = camera_source(site, cam, opts.source)
                cap, is_file = _open_source(source)
            except ValueError:
                token.undeclare()
                raise
        else:
            cam = opts.camera
            token = session.liveliness().declare_token(keys.alive("detector", f"{cam}/{instance}"))
        log.info("camera %s: source %s, model %s", cam, source, model.name)
        pub = session.declare_publisher(
            keys.detections(cam),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        status_pub = session.declare_publisher(keys.status_of("detector", cam))
        frames: BoundedQueue[tuple[int, float, np.ndarray]] = BoundedQueue(opts.queue)
        live = None if cap is not None else LiveSource(source, stop, name=cam)
        fps = opts.fps or (float(cap.get(cv2.CAP_PROP_FPS) or 0.0) if cap else 0.0) or 10.0
        start, first = (
            replay_start(opts.start_at, fps, cap, time.time()) if is_file else (time.time(), 0)
        )
        clock = HostClock(opts.clock_offset_s, opts.clock_drift, time.time())
        ended = threading.Event()
        read_error: list[str] = []

        def live_reader(src: LiveSource) -> None:
            seq = 0
            try:
                while (got := src.read()) is not None:
                    frames.put((seq, got[0] + clock.skew(got[0]), got[1]))
                    seq += 1
            except Exception as e:  # a broken decoder: report it, end this camera only
                read_error.append(f"{type(e).__name__}: {e}")
            finally:
                src.release()
                ended.set()

        def reader() -> None:
            assert cap is not None
            seq = first
            try:
                while not stop.is_set():
                    if is_file and opts.realtime:
                        wait = start + seq / (fps * opts.replay_speed) - time.time()
                        if wait > 0 and stop.wait(wait):
                            break
                    ok, frame = cap.read()
                    if not ok and is_file and opts.loop and seq > first:
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        ok, frame = cap.read()
                    if not ok:
                        break
                    # The video's time; a drill's skewed clock shifts it as it would a live
                    # camera's stamps (the replay itself stays paced by the wall clock).
                    now = time.time()
                    t = (start + seq / fps if is_file else now) + clock.skew(now)
                    frames.put((seq, t, frame))
                    seq += 1
                    if is_file and not opts.realtime:
                        # Evaluation replay: never drop, wait for inference to catch up.
                        while len(frames) >= opts.queue and not stop.is_set():
                            time.sleep(0.001)
            except Exception as e:  # a broken stream: report it, end this camera only
                read_error.append(f"{type(e).__name__}: {e}")
            finally:
                ended.set()

        th = threading.Thread(
            target=reader if live is None else live_reader,
            args=() if live is None else (live,),
            name=f"read-{cam}",
            daemon=True,
        )
        th.start()
        published, infer_ms, last_status = 0, 0.0, 0.0

        def status() -> StatusMessage:
            return StatusMessage(
                t=time.time(),
                service="detector",
                instance=instance,
                cams={cam: "up" if live is None else live.state},
                counts={
                    "reconnects": 0 if live is None else live.reconnects,
                    "frames": frames.put_count,
                    "dropped": frames.dropped,
                    "queued": len(frames),
                    "queue_high": frames.high_water,
                    "published": published,
                    "infer_us": int(infer_ms * 1000),
                },
            )

        heartbeat = Heartbeat()
        while not stop.is_set():
            heartbeat.beat()
            item = frames.get(timeout=0.1)
            if item is None:
                if ended.is_set() and not len(frames):
                    break
                if time.time() - last_status >= opts.status_period_s:
                    last_status = time.time()  # a live camera waiting for its stream says so
                    status_pub.put(encode(status()))
                continue
            seq, t, frame = item
            t0 = time.perf_counter()
            d = det(frame)
            ms = (time.perf_counter() - t0) * 1e3
            infer_ms = 0.9 * infer_ms + 0.1 * ms if published else ms  # smoothed for status
            h, w = frame.shape[:2]
            msg = DetectionsMessage(
                cam=cam,
                seq=seq,
                t=t,
                size=(w, h),
                boxes=d.rows(),
                sent=clock.now(),
            )
            pub.put(encode(msg))
            published += 1
            if time.time() - last_status >= opts.status_period_s:
                last_status = time.time()
                status_pub.put(encode(status()))
        stop.set()
        th.join(timeout=2.0)
        status_pub.put(encode(status()))  # the final counts
        if cap is not None:
            cap.release()
        if read_error:
            log.error("camera %s: source %s failed: %s", cam, source, read_error[0])
        log.info(
            "camera %s: %d frames read, %d published, %d dropped (inference behind)",
            cam,
            frames.put_count,
            published,
            frames.dropped,
        )
        token.undeclare()
        return 1 if read_error else 0


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("detector", help="one camera: frames -> detections on the bus")
    d = DetectorOptions
    add_site_argument(p)
    p.add_argument(
        "--camera",
        default=os.environ.get("VTWIN_CAMERA", "auto"),
        help="camera id of the site, or 'auto' to claim a free one ($VTWIN_CAMERA)",
    )
    p.add_argument(
        "--source",
        default=os.environ.get("VTWIN_SOURCE") or None,
        help="video file, RTSP URL or device number; '{camera}' is replaced by the camera id "
        "($VTWIN_SOURCE; default: the camera's source in the site file)",
    )
    p.add_argument(
        "--model",
        type=Path,
        default=os.environ.get("VTWIN_MODEL") or None,
        help="ONNX detect model: a file (ours or a YOLO11/YOLOv8 export), or 'vtwin' / "
        "'vtwin-int8' for the shipped float / INT8 one ($VTWIN_MODEL; default: the camera's "
        "model in the site file, else vtwin)",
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
        source=args.source,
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
