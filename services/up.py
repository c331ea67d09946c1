"""``vtwin up``: router, detectors, tracker, collision service and logger as separate processes.

Children are started with ``subprocess`` (fork and exec at once: no child ever inherits an open
Zenoh session) running ``python -m vtwin.cli <service> ...``, and connect to the router
through ``VTWIN_ZENOH_CONNECT``. ``vtwin up`` shows the site's status while they run and on
Ctrl-C or SIGTERM stops them in order (detectors first, router last): SIGTERM, then SIGKILL
after a grace period, and waits for every one, so nothing is left behind.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from vtwin.common.alignment import AlignConfig
from vtwin.common.site import SiteConfig
from vtwin.services.bus import DEFAULT_ROUTER, Keys, StopFlag, add_site_argument
from vtwin.services.logger import DEFAULT_DB
from vtwin.services.signals import send, timeline

__all__ = ["ProcessGroup", "UpOptions", "add_parser", "resolve_sources", "run", "run_up"]

log = logging.getLogger("vtwin.up")


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes]
    role: str


@dataclass
class ProcessGroup:
    """Child processes of one deployment, stopped in reverse start order by role."""

    env: dict[str, str]
    log_dir: Path | None = None
    children: list[Child] = field(default_factory=list)

    def start(
        self,
        name: str,
        args: Sequence[str],
        role: str | None = None,
        env: Mapping[str, str] | None = None,
    ) -> Child:
        """Start ``vtwin <args>``; ``env`` adds to the group's environment (a service's own
        credentials)."""
        argv = [sys.executable, "-m", "vtwin.cli", *args]
        out = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - child keeps it
        proc = subprocess.Popen(
            argv,
            env={**self.env, **(env or {})},
            stdout=out if out is not None else None,
            stderr=subprocess.STDOUT if out is not None else None,
            stdin=subprocess.DEVNULL,
        )
        if out is not None:
            out.close()
        child = Child(name, argv, proc, role or name)
        self.children.append(child)
        log.debug("started %s (pid %d): %s", name, proc.pid, " ".join(argv))
        return child

    def running(self, role: str | None = None) -> list[Child]:
        return [
            c for c in self.children if c.proc.poll() is None and (role is None or c.role == role)
        ]

    def stop(self, roles: Sequence[str] | None = None, grace_s: float = 5.0) -> None:
        """SIGTERM the children of ``roles`` (all when None), SIGKILL whoever outlives
        ``grace_s``, and reap them all."""
        targets = [c for c in self.children if roles is None or c.role in roles]
        for c in targets:
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        deadline = time.time() + grace_s
        for c in targets:
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.time()))
            except subprocess.TimeoutExpired:
                log.warning(
                    "%s (pid %d) did not stop in %.0f s: killed", c.name, c.proc.pid, grace_s
                )
                c.proc.kill()
                c.proc.wait()

    def stop_all(self, grace_s: float = 5.0) -> None:
        for roles in (("detector",), ("tracker",), ("collision",), ("logger",), ("router",)):
            self.stop(roles, grace_s)
        self.stop(None, grace_s)


@dataclass(frozen=True)
class UpOptions:
    site: Path
    sources: tuple[str, ...] = ()
    cameras: int | None = None
    listen: str = DEFAULT_ROUTER
    db: Path = DEFAULT_DB
    model: Path | None = None
    realtime: bool = True
    replay_speed: float = 1.0
    loop: bool = False
    exit_when_done: bool = False
    log_dir: Path | None = None
    start_delay_s: float = 4.0
    quiet: bool = False
    queue: int | None = None  # detectors' frame queue (default: the detector's)
    max_wait_ms: float | None = None  # the tracker's wait for a slow camera (default: its own)
    stall_s: float | None = None  # the tracker stops waiting for a camera silent this long
    turn_counts: Path | None = None  # the tracker keeps its seen turn counts here
    detectors: int | None = None  # detector processes, the cameras shared out (None: one each)


def resolve_sources(
    site: SiteConfig, sources: Sequence[str], cameras: int | None
) -> list[tuple[str, str]]:
    """``(camera, source)`` per detector: a folder holds ``<camera>.mp4`` files; otherwise one
    source per camera in site order; none: each camera's ``source`` in the site file."""
    from vtwin.services.detector import camera_source

    cams = [c.id for c in site.cameras]
    if cameras is not None:
        if not 1 <= cameras <= len(cams):
            raise ValueError(f"--cameras {cameras}: the site has {len(cams)} camera(s)")
        cams = cams[:cameras]
    if not sources:
        return [(c, camera_source(site, c, None)) for c in cams]
    if len(sources) == 1 and Path(sources[0]).is_dir():
        folder = Path(sources[0])
        missing = [c for c in cams if not (folder / f"{c}.mp4").is_file()]
        if missing:
            raise ValueError(f"{folder}: no video for camera(s) {', '.join(missing)}")
        return [(c, str(folder / f"{c}.mp4")) for c in cams]
    if len(sources) != len(cams):
        raise ValueError(
            f"{len(sources)} source(s) for {len(cams)} camera(s) ({', '.join(cams)}); "
            "give one per camera or a folder of <camera>.mp4 files"
        )
    return list(zip(cams, sources, strict=True))


def check_sources(pairs: Sequence[tuple[str, str]], fps: float | None = None) -> None:
    """Every file source exists, OpenCV reads a frame of it and (given the site's ``fps``) it
    was recorded at that rate; a URL or device number is taken as given (a live camera may
    come up later)."""
    from vtwin.services.detector import check_source

    for cam, src in pairs:
        problem = check_source(src, fps)
        if problem:
            raise ValueError(f"camera {cam}: source {src}: {problem}")


def child_env(connect: str) -> dict[str, str]:
    env = dict(os.environ)
    env["VTWIN_ZENOH_CONNECT"] = connect
    env.pop("VTWIN_ZENOH_LISTEN", None)
    env.pop("VTWIN_ZENOH_MODE", None)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def start_services(group: ProcessGroup, opts: UpOptions) -> None:
    """Router, logger, collision service and tracker; returns once the router listens."""
    from vtwin.services.bus import port_in_use
    from vtwin.services.router import wait_for_endpoint

    if port_in_use(opts.listen):
        raise RuntimeError(
            f"{opts.listen} is already in use (another `vtwin up` or `vtwin router`?): stop "
            "that, or give this one another port with --listen tcp/127.0.0.1:PORT"
        )
    group.start("router", ["router", "--listen", opts.listen])
    if not wait_for_endpoint(opts.listen, 15.0):
        raise RuntimeError(f"the router did not start listening on {opts.listen}")
    site = str(opts.site)
    group.start("logger", ["logger", "--db", str(opts.db), "--site", site])
    group.start("collision", ["collision", "--site", site])
    tracker = ["tracker", "--site", site]
    if opts.max_wait_ms is not None:
        tracker += ["--max-wait-ms", str(opts.max_wait_ms)]
    if opts.stall_s is not None:
        tracker += ["--stall-s", str(opts.stall_s)]
    if opts.turn_counts is not None:
        tracker += ["--turn-counts", str(opts.turn_counts)]
    group.start("tracker", tracker)


def mid_slot_start(delay_s: float, period_s: float = AlignConfig.period_s) -> float:
    """A replay's start ``delay_s`` from now, at the centre of one of the tracker's slots: a
    frame of a replay at the tick rate then sits mid-slot, as in the in-process replay (frame
    ``k`` at ``k / fps``), and a capture time a few milliseconds off (transit, a camera clock
    correction) stays in the same slot."""
    return math.ceil((time.time() + delay_s) / period_s) * period_s


def start_detectors(
    group: ProcessGroup, opts: UpOptions, pairs: Sequence[tuple[str, str]], start_at: float
) -> None:
    n = min(opts.detectors or len(pairs), len(pairs))
    # Cameras shared out in site order: the first process takes the first ceil(K / n), ...
    groups = [list(pairs[k * len(pairs) // n : (k + 1) * len(pairs) // n]) for k in range(n)]
    for group_pairs in groups:
        cams = [cam for cam, _ in group_pairs]
        args = ["detector", "--site", str(opts.site), "--camera", ",".join(cams)]
        for _, src in group_pairs:
            args += ["--source", src]
        args += ["--start-at", f"{start_at:.3f}"]
        if opts.model is not None:
            args += ["--model", str(opts.model)]
        if not opts.realtime:
            args.append("--as-fast-as-possible")
        if opts.replay_speed != 1.0:
            args += ["--replay-speed", str(opts.replay_speed)]
        if opts.loop:
            args.append("--loop")
        if opts.queue is not None:
            args += ["--queue", str(opts.queue)]
        group.start(f"detector-{'+'.join(cams)}", args, role="detector")


def signal_truth(sources: Sequence[str]) -> Path | None:
    """A twin scenario folder's truth file, when its signals should be replayed beside the
    videos (one folder source holding ``truth.msgpack``)."""
    if len(sources) == 1 and (Path(sources[0]) / "truth.msgpack").is_file():
        return Path(sources[0]) / "truth.msgpack"
    return None


def run_up(opts: UpOptions, stop: StopFlag | None = None) -> int:
    from vtwin.services.watch import StatusBoard

    stop = stop or StopFlag()
    if opts.queue is not None and opts.queue < 1:
        raise ValueError(f"--queue must be at least 1 frame, got {opts.queue}")
    if opts.max_wait_ms is not None and not opts.max_wait_ms >= 0:
        raise ValueError(f"--max-wait-ms must be >= 0, got {opts.max_wait_ms}")
    if opts.stall_s is not None and not opts.stall_s > 0:
        raise ValueError(f"--stall-s must be > 0, got {opts.stall_s}")
    if opts.detectors is not None and opts.detectors < 1:
        raise ValueError(f"--detectors must be at least 1 process, got {opts.detectors}")
    site = SiteConfig.load(opts.site)
    if not site.paths_file.is_file():
        raise ValueError(
            f"{opts.site}: paths file {site.paths_file} not found; build it with `vtwin paths "
            f"build --site {opts.site} --out {site.paths_file}` (a twin suite) or learn it from "
            f"recorded traffic with `vtwin paths learn --tracks tracks.csv --out "
            f"{site.paths_file}`"
        )
    # Everything the children will read is checked first: a bad file starts nothing.
    from vtwin.common.detection import Detector
    from vtwin.common.paths import PathMap
    from vtwin.services.detector import camera_model

    PathMap.load(site.paths_file)
    pairs = resolve_sources(site, opts.sources, opts.cameras)
    for model in {camera_model(site, cam, opts.model) for cam, _ in pairs}:
        Detector(model)
    check_sources(pairs, site.fps)
    group = ProcessGroup(child_env(opts.listen), opts.log_dir)
    try:
        start_services(group, opts)
        start_at = mid_slot_start(opts.start_delay_s, 1.0 / site.fps)
        truth = signal_truth(opts.sources)
        # The scenario's signal feed, stamped like its frames (sent again every 2 s for a
        # collision service that restarts); from this process: no interpreter more to start
        # while the detectors load.
        feed = timeline(truth, start_at) if truth is not None and not opts.loop else []
        keys = Keys(site.site)
        start_detectors(group, opts, pairs, start_at)
        print(
            f"vtwin up: site {site.site}, {len(pairs)} camera(s), router {opts.listen}, "
            f"database {opts.db}; Ctrl-C stops",
            flush=True,
        )
        with StatusBoard(site.site, opts.listen) as board:
            while True:
                send(board.session, keys, feed)
                if stop.wait(2.0):
                    break
                if not opts.quiet:
                    print(board.line(), flush=True)
                dead = [
                    c for c in group.children if c.role != "detector" and c.proc.poll() is not None
                ]
                if dead:
                    names = ", ".join(f"{c.name} (exit {c.proc.returncode})" for c in dead)
                    print(f"vtwin up: {names} stopped; stopping the rest", file=sys.stderr)
                    return 1
                if opts.exit_when_done and not group.running("detector"):
                    time.sleep(1.0)  # the last ticks reach the collision service and logger
                    break
        failed = [
            c for c in group.children if c.role == "detector" and c.proc.returncode not in (None, 0)
        ]
        if failed:
            names = ", ".join(f"{c.name} (exit {c.proc.returncode})" for c in failed)
            print(f"vtwin up: {names} failed; see its log", file=sys.stderr)
            return 1
        return 0
    finally:
        group.stop_all()


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("up", help="start router, detectors, tracker, collision and logger")
    d = UpOptions
    add_site_argument(p)
    p.add_argument(
        "--sources",
        nargs="*",
        default=[],
        help="one source per camera, or a folder of <camera>.mp4 files (default: each "
        "camera's source in the site file)",
    )
    p.add_argument("--cameras", type=int, default=d.cameras, help="use the first N cameras")
    p.add_argument(
        "--detectors",
        type=int,
        default=d.detectors,
        help="detector processes, the cameras shared out among them (default: one per camera)",
    )
    p.add_argument("--listen", default=d.listen, help="router endpoint")
    p.add_argument("--db", type=Path, default=d.db, help="SQLite file of the logger")
    p.add_argument("--model", type=Path, default=d.model, help="ONNX detect model")
    p.add_argument("--as-fast-as-possible", action="store_true", help="replay files unpaced")
    p.add_argument(
        "--replay-speed", type=float, default=d.replay_speed, help="files: multiple of real time"
    )
    p.add_argument("--exit-when-done", action="store_true", help="stop when every source ends")
    p.add_argument("--log-dir", type=Path, default=d.log_dir, help="one log file per service")
    p.add_argument("--quiet", action="store_true", help="no status lines")
    p.add_argument(
        "--start-delay",
        type=float,
        default=d.start_delay_s,
        help="seconds from start to frame 0 of file sources (detectors load their model)",
    )
    p.add_argument(
        "--queue",
        type=int,
        default=d.queue,
        help="frames each detector buffers before dropping the oldest (default: the "
        "detector's); with a large --max-wait-ms, a replay that drops nothing on a slow machine",
    )
    p.add_argument(
        "--max-wait-ms",
        type=float,
        default=d.max_wait_ms,
        help="longest the tracker waits for a slow camera's frame (default: the tracker's)",
    )
    p.add_argument(
        "--stall-s",
        type=float,
        default=d.stall_s,
        help="the tracker stops waiting for a camera silent this long (default: the tracker's)",
    )
    p.add_argument(
        "--turn-counts",
        type=Path,
        default=d.turn_counts,
        help="JSON file where the tracker keeps the turn counts it saw across restarts "
        "(default: not kept, so a replay runs the same each time)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    stop = StopFlag().install()
    opts = UpOptions(
        site=args.site,
        sources=tuple(args.sources),
        cameras=args.cameras,
        listen=args.listen,
        db=args.db,
        model=args.model,
        realtime=not args.as_fast_as_possible,
        replay_speed=args.replay_speed,
        exit_when_done=args.exit_when_done,
        log_dir=args.log_dir,
        quiet=args.quiet,
        start_delay_s=args.start_delay,
        queue=args.queue,
        max_wait_ms=args.max_wait_ms,
        stall_s=args.stall_s,
        turn_counts=args.turn_counts,
        detectors=args.detectors,
    )
    return run_up(opts, stop)
