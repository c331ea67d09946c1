"""``vtwin tracker``: detections of every camera -> fused tracks with path hypotheses.

Subscribes ``vtwin/<site>/cam/*/detections``; aligns the frames of the live cameras by capture
time (:class:`vtwin.common.alignment.FrameAligner`, bounded wait, late frames counted); projects,
merges, tracks, associates and predicts (:class:`vtwin.common.pipeline.FusionStage`); publishes
``vtwin/<site>/tracks``. A camera is waited for while its detector's liveliness token is alive
(Zenoh drops the token of a silent session after the lease, 1 s by default) *and* it has not
gone silent for ``stall_s`` after a frame (one yet to send its first is waited for); status
on ``vtwin/<site>/status`` reports each camera ``up`` (frames flowing), ``waiting`` (token
alive, no frame yet), ``stalled`` (token alive, frames stopped) or ``down`` (no token).

Each camera's clock is measured against the tracker's from when its messages were sent and
arrived (:class:`vtwin.common.clock.CameraClocks`) and reported in status (``offsets``); small
steady offsets are corrected before alignment, so a camera host whose clock is off neither
fuses its vehicles with the wrong instant nor goes late for good. A camera whose clock is off by
more than ``--max-clock-offset-s`` is reported ``clock`` and its frames are not used (counted
``clock_off``) until its host's clock is fixed.

The route prior's live part (tracks seen finishing on each path) is kept across restarts with
``--turn-counts FILE`` (:class:`TurnCountsFile`; ``vtwin up`` keeps it beside the database).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import zenoh

from vtwin.common.alignment import AlignConfig, FrameAligner, FrameRates, Tick
from vtwin.common.clock import CameraClocks, ClockConfig
from vtwin.common.messages import (
    DetectionsMessage,
    MessageError,
    StatusMessage,
    decode_detections,
    encode,
)
from vtwin.common.paths import PathMap
from vtwin.common.pipeline import FusionStage
from vtwin.common.site import SiteConfig
from vtwin.services.bus import (
    BoundedQueue,
    Heartbeat,
    Keys,
    StopFlag,
    TickTimes,
    ZenohOptions,
    add_site_argument,
    add_zenoh_arguments,
    instance_id,
    open_session,
)

__all__ = ["TrackerOptions", "add_parser", "run", "run_tracker"]

log = logging.getLogger("vtwin.tracker")


TURN_COUNTS_FORMAT = "vtwin-turn-counts"
SAVE_TURNS_S = 60.0  # how often changed turn counts are written


class TurnCountsFile:
    """The turn counts a tracker saw (tracks finishing on each path: the route prior's live
    part), kept across restarts in a small JSON file (``--turn-counts``): read at start,
    written whole and renamed into place when they changed, once a minute and at exit. A file
    that is not one stops the start, naming it (it is never overwritten); counts for paths the
    map does not have are kept in the file, unused; a write that fails is logged once, shown in
    status (``info.turn_counts``) and tried again."""

    def __init__(self, file: Path, site: str) -> None:
        self.file, self.site = file, site
        self.unknown: dict[str, float] = {}  # counts of paths the map does not have
        self.state = "not saved yet"
        self._written: dict[str, float] | None = None

    def load(self) -> dict[str, float]:
        """The counts in the file ({} when there is none yet)."""
        if not self.file.exists():
            return {}
        try:
            doc = json.loads(self.file.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"{self.file}: not a turn counts file: {exc}") from None
        if not isinstance(doc, dict) or doc.get("format") != TURN_COUNTS_FORMAT:
            raise ValueError(f"{self.file}: not a turn counts file (format {TURN_COUNTS_FORMAT})")
        if doc.get("site") != self.site:
            raise ValueError(
                f"{self.file}: turn counts of site {doc.get('site')!r}, not {self.site!r}"
            )
        counts = doc.get("counts")
        if not isinstance(counts, dict):
            counts = None
        ok = counts is not None and all(
            isinstance(k, str)
            and isinstance(v, int | float)
            and not isinstance(v, bool)
            and math.isfinite(v)
            and v >= 0
            for k, v in counts.items()
        )
        if not ok or counts is None:
            raise ValueError(f"{self.file}: counts must map path ids to numbers >= 0")
        self._written = {k: float(v) for k, v in counts.items()}
        self.state = "saved"
        return dict(self._written)

    def save(self, counts: Mapping[str, float]) -> None:
        """Write ``counts`` (and the unknown paths' counts) if they changed; never raises."""
        out = {**self.unknown, **counts}
        if out == self._written:
            return
        doc = {"format": TURN_COUNTS_FORMAT, "version": 1, "site": self.site, "counts": out}
        tmp = self.file.with_name(self.file.name + ".tmp")
        try:
            tmp.write_text(json.dumps(doc, sort_keys=True, indent=1))
            os.replace(tmp, self.file)
        except OSError as exc:
            if not self.state.startswith("not saved:"):
                log.warning("turn counts not saved to %s (%s): tried again", self.file, exc)
            self.state = f"not saved: {exc.strerror or exc}"
            return
        if self.state.startswith("not saved:"):
            log.info("turn counts saved to %s again", self.file)
        self._written, self.state = out, "saved"


@dataclass(frozen=True)
class TrackerOptions:
    site: Path
    zenoh: ZenohOptions
    paths: Path | None = None
    tick_s: float | None = None  # None: one frame of the site's cameras (1 / its fps)
    max_wait_s: float = AlignConfig.max_wait_s
    queue: int = 1024
    status_period_s: float = 1.0
    stall_s: float = 1.0
    max_clock_offset_s: float = ClockConfig.max_offset_s
    turn_counts: Path | None = None  # where seen turn counts are kept (None: memory only)


def load_site_and_paths(site_file: Path, paths: Path | None) -> tuple[SiteConfig, PathMap]:
    site = SiteConfig.load(site_file)
    pfile = paths or site.paths_file
    if not Path(pfile).is_file():
        raise ValueError(
            f"{site_file}: paths file {pfile} not found (build it with 'vtwin paths build')"
        )
    return site, PathMap.load(pfile)


def run_tracker(opts: TrackerOptions, stop: StopFlag | None = None) -> int:
    stop = stop or StopFlag()
    if not opts.max_clock_offset_s > ClockConfig.deadband_s:
        raise ValueError(
            f"--max-clock-offset-s must be more than {ClockConfig.deadband_s} s (offsets "
            f"within that are left alone), got {opts.max_clock_offset_s}"
        )
    if opts.tick_s is not None and not opts.tick_s > 0:
        raise ValueError(f"--tick-s must be > 0 seconds, got {opts.tick_s}")
    site, path_map = load_site_and_paths(opts.site, opts.paths)
    keys = Keys(site.site)
    stage = FusionStage(site, path_map)
    predictor = stage.pipeline.predictor
    turns = None if opts.turn_counts is None else TurnCountsFile(opts.turn_counts, site.site)
    if turns is not None:
        before = turns.load()
        turns.unknown = {p: before[p] for p in predictor.add_seen(before)}
        log.info(
            "turn counts from %s: %d tracks on %d paths%s",
            turns.file,
            round(sum(n for p, n in before.items() if p not in turns.unknown)),
            len(before) - len(turns.unknown),
            f" (kept, unused: {', '.join(sorted(turns.unknown))}, not in the path map)"
            if turns.unknown
            else "",
        )
    known = {c.id for c in site.cameras}
    aligner: FrameAligner[DetectionsMessage] = FrameAligner(
        AlignConfig(
            period_s=1.0 / site.fps if opts.tick_s is None else opts.tick_s,
            max_wait_s=opts.max_wait_s,
        )
    )
    rates = FrameRates(site.fps)  # each camera's rate against the site's fps
    wrong_rate: set[str] = set()  # cameras warned about (again once back in line and off)
    inbox: BoundedQueue[tuple[float, bytes]] = BoundedQueue(opts.queue)
    clocks = CameraClocks(ClockConfig(max_offset_s=opts.max_clock_offset_s))
    clock_off = 0  # frames not used: their camera's clock too far off to correct
    clock_corrected = 0  # frames whose capture time was put on our clock
    rejected: Counter[str] = Counter()
    live: dict[str, set[str]] = {}  # camera -> instances holding its token
    live_lock = threading.Lock()
    instance = instance_id()
    last_frame: dict[str, float] = {}  # camera -> wall time its latest frame arrived
    joined: set[str] = set()  # cameras whose detector (re)declared its token since last loop

    def on_detections(sample: zenoh.Sample) -> None:
        inbox.put((time.time(), sample.payload.to_bytes()))

    def on_alive(sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) < 6:
            return
        cam, inst = parts[4], parts[5]
        with live_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                live.setdefault(cam, set()).add(inst)
                joined.add(cam)
            else:
                live.get(cam, set()).discard(inst)

    with open_session(opts.zenoh) as session:
        token = session.liveliness().declare_token(keys.alive("tracker", instance))
        pub = session.declare_publisher(
            keys.tracks,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        status_pub = session.declare_publisher(keys.status)  # the site's status
        sub = session.declare_subscriber(keys.detections("*"), on_detections)
        alive_sub = session.liveliness().declare_subscriber(
            keys.alive("detector", "**"), on_alive, history=True
        )

        tick_times = TickTimes()
        in_ticks = [0]  # camera frames in the ticks published (a replay compares it)

        def publish(tick: Tick[DetectionsMessage]) -> None:
            t0 = time.perf_counter()
            try:
                tracks, _ = stage.step(tick.t, {cam: m for cam, (_, m) in tick.frames.items()})
            except Exception:  # a bug on odd input must not stop the site: skip this tick
                rejected["tick_error"] += 1
                log.exception("tick at %.3f failed; skipped", tick.t)
                return
            pub.put(encode(tracks))
            in_ticks[0] += len(tick.frames)
            tick_times.add(time.perf_counter() - t0)

        log.info("tracker for site %s: %d cameras, %d paths", site.site, len(known), len(path_map))
        published, last_status, last_turns = 0, 0.0, time.time()
        last_cams: dict[str, str] = {}
        heartbeat = Heartbeat()
        while not stop.is_set():
            heartbeat.beat()
            deadline = aligner.next_deadline()
            wait = 0.05 if deadline is None else max(0.0, min(0.05, deadline - time.time()))
            item = inbox.get(timeout=wait)
            items = ([item] if item is not None else []) + inbox.drain()
            for arrived, payload in items:
                try:
                    msg = decode_detections(payload)
                except MessageError as e:
                    rejected[e.field.split("[")[0].split(".")[0] or "payload"] += 1
                    log.warning("rejected a detections message: %s", e)
                    continue
                if msg.cam not in known:
                    rejected["cam"] += 1
                    log.warning("rejected detections of unknown camera %r", msg.cam)
                    continue
                if msg.sent is not None and clocks.observe(msg.cam, msg.sent, arrived):
                    o = clocks.offset(msg.cam) or 0.0
                    if not clocks.flagged(msg.cam):
                        log.info(
                            "camera %s: clock %+.3f s off ours: its frames used again", msg.cam, o
                        )
                    else:
                        log.warning(
                            "camera %s: clock %+.3f s off ours, more than --max-clock-offset-s"
                            " %.3g: its frames are not used until its host's clock is fixed",
                            msg.cam,
                            o,
                            opts.max_clock_offset_s,
                        )
                t = clocks.correct(msg.cam, msg.t)
                if t is None:
                    clock_off += 1
                    continue
                if t != msg.t:
                    clock_corrected += 1
                    msg = replace(msg, t=t)
                aligner.add(msg.cam, t, msg, arrived)
                rates.add(msg.cam, msg.t)
                last_frame[msg.cam] = arrived
            with live_lock:
                alive = {c for c, inst in live.items() if inst}
                for c in joined:  # a new detector: wait for its first frame afresh
                    last_frame.pop(c, None)
                joined.clear()
            now = time.time()
            # Waited for: alive, and not silent for stall_s since its last frame (a camera yet
            # to send its first frame is waited for, at most max_wait_s a slot, as at start-up).
            up = {
                c
                for c in alive
                if now - last_frame.get(c, now) <= opts.stall_s and not clocks.flagged(c)
            }
            aligner.set_live(up)
            for tick in aligner.ready(time.time()):
                publish(tick)
                published += 1
            cams = {
                c: ("up" if c in last_frame else "waiting")
                if c in up
                else "clock"
                if c in alive and clocks.flagged(c)
                else "stalled"
                if c in alive
                else "down"
                for c in sorted(known)
            }
            if turns is not None and time.time() - last_turns >= SAVE_TURNS_S:
                last_turns = time.time()
                turns.save(predictor.seen_counts())
            # Once a second, and at once when a camera changes state.
            if time.time() - last_status >= opts.status_period_s or cams != last_cams:
                last_status, last_cams = time.time(), cams
                off = rates.off()
                for c in sorted(set(off) - wrong_rate):
                    log.warning(
                        "camera %s sends %.1f frames a second, but the site's cameras run at "
                        "%g (the site file's fps): set the camera's stream to %g fps, or fps to "
                        "its rate",
                        c,
                        off[c],
                        site.fps,
                        site.fps,
                    )
                wrong_rate = set(off)
                info = {} if turns is None else {"turn_counts": turns.state}
                if off:
                    info["frame_rates_off"] = ", ".join(f"{c} {r:.1f}" for c, r in off.items())
                status_pub.put(
                    encode(
                        StatusMessage(
                            t=last_status,
                            service="tracker",
                            instance=instance,
                            cams=cams,
                            info=info,
                            counts={
                                "received": inbox.put_count,
                                "dropped": inbox.dropped,
                                "queued": len(inbox),
                                "queue_high": inbox.high_water,
                                "late": aligner.late,
                                "stale": aligner.stale,
                                "replaced": aligner.replaced,
                                "timed_out": aligner.timed_out,
                                "clock_off": clock_off,
                                "clock_corrected": clock_corrected,
                                "ticks": published,
                                "frames_in_ticks": in_ticks[0],
                                "turns_seen": round(float(predictor.seen.sum())),
                                **tick_times.counts(),
                                "rejected": sum(rejected.values()),
                                **{f"rejected_{k}": v for k, v in rejected.items()},
                            },
                            offsets={c: round(o, 4) for c, o in clocks.offsets().items()},
                        )
                    )
                )
        for tick in aligner.flush():
            publish(tick)
        if turns is not None:
            turns.save(predictor.seen_counts())
        sub.undeclare()
        alive_sub.undeclare()
        token.undeclare()
    return 0


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("tracker", help="fuse all cameras, track, associate, predict")
    d = TrackerOptions
    add_site_argument(p)
    p.add_argument("--paths", type=Path, default=d.paths, help="path map (default: the site's)")
    p.add_argument(
        "--tick-s",
        type=float,
        default=d.tick_s,
        help="tick length, seconds: one frame per camera per tick (default: 1 / the site's "
        "fps, 0.05 for 20 fps cameras)",
    )
    p.add_argument(
        "--max-wait-ms",
        type=float,
        default=d.max_wait_s * 1000.0,
        help="longest wait for a slow camera",
    )
    p.add_argument(
        "--stall-s",
        type=float,
        default=d.stall_s,
        help="stop waiting for a camera whose frames stopped this long ago (status: stalled)",
    )
    p.add_argument(
        "--max-clock-offset-s",
        type=float,
        default=d.max_clock_offset_s,
        help="correct a camera host's clock offset up to this; beyond it the camera is "
        "reported 'clock' and its frames are not used",
    )
    p.add_argument(
        "--turn-counts",
        type=Path,
        default=Path(env) if (env := os.environ.get("VTWIN_TURN_COUNTS")) else None,
        help="JSON file where the turn counts seen (the route prior) are kept across restarts "
        "($VTWIN_TURN_COUNTS; default: not kept)",
    )
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    stop = StopFlag().install()
    opts = TrackerOptions(
        site=args.site,
        zenoh=ZenohOptions.from_args(args),
        paths=args.paths,
        tick_s=args.tick_s,
        max_wait_s=args.max_wait_ms / 1000.0,
        stall_s=args.stall_s,
        max_clock_offset_s=args.max_clock_offset_s,
        turn_counts=args.turn_counts,
    )
    return run_tracker(opts, stop)
