"""``vtwin collision``: tracks -> collision probabilities on ``vtwin/<site>/zone/<zone>/collision``.

Each zone's messages go through a Zenoh AdvancedPublisher (cache, heartbeat miss detection,
publisher detection) so a logger that restarts, or misses samples while the router restarts,
recovers them. The service follows the tracker's liveliness token (status ``info.tracker``: up or
down) and counts tracker restarts (``tracker_restarts``: the tracks' ``seq`` went back), so a
restarted tracker's fresh track ids are visible as such. Capture-to-publish latency (now minus
the tick's capture time) is measured for every tick (after its messages are out) and reported
in status (p50, p99 over the last 1000 ticks).
"""

from __future__ import annotations

import argparse
import logging
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
import zenoh.ext as zext

from vtwin.common.messages import (
    MessageError,
    StatusMessage,
    TracksMessage,
    decode_signal,
    decode_tracks,
    encode,
)
from vtwin.common.paths import PathMap, PathMapError
from vtwin.common.pipeline import CollisionStage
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

__all__ = ["CollisionOptions", "add_parser", "collision_publisher", "run", "run_collision"]

log = logging.getLogger("vtwin.collision")

# Per zone, what a restarted logger (or a late subscriber) can recover: a minute at 20 ticks a
# second, one message per risky pair and tick. A count, not an age (Zenoh's cache is counted);
# bounded small enough that it is full within minutes, so memory levels off.
CACHE_SAMPLES = 1200


@dataclass(frozen=True)
class CollisionOptions:
    site: Path
    zenoh: ZenohOptions
    queue: int = 64
    status_period_s: float = 1.0
    paths: Path | None = None  # the path map whose rules of the road apply (default: the site's)
    cache: int = CACHE_SAMPLES  # collision messages kept per zone for late subscribers

    def __post_init__(self) -> None:
        if self.cache < 1:
            raise ValueError(f"--cache must be at least 1 message per zone, got {self.cache}")


def load_path_map(site: SiteConfig, paths: Path | None = None) -> PathMap | None:
    """The path map whose rules of the road the collision test follows (``paths`` or the
    site's ``paths_file``; the rules are the site file's ``junctions``, else the map's own), or
    None where there is none: every conflict is then judged by the forecast alone."""
    pfile = paths or site.paths_file
    if not Path(pfile).exists():
        if paths is not None:
            raise PathMapError(f"{paths}: paths file not found")
        log.info("no path map at %s: no rules of the road, the forecast alone", pfile)
        return None
    return PathMap.load(pfile)


def collision_publisher(session: zenoh.Session, key: str, cache: int = CACHE_SAMPLES) -> Any:
    """The AdvancedPublisher collision messages go through (see docs/design.md); it keeps the
    last ``cache`` messages for subscribers that recover what they missed."""
    return zext.declare_advanced_publisher(
        session,
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        cache=zext.CacheConfig(max_samples=cache),
        sample_miss_detection=zext.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None),
        publisher_detection=True,
    )


def run_collision(opts: CollisionOptions, stop: StopFlag | None = None) -> int:
    stop = stop or StopFlag()
    site = SiteConfig.load(opts.site)
    keys = Keys(site.site)
    path_map = load_path_map(site, opts.paths)
    stage = CollisionStage.for_site(site, path_map)
    if path_map is not None and stage.model is not None:
        rules = stage.model.rules
        log.info(
            "rules of the road from %s: %d conflicts, %d with a path that gives way",
            site.where if site.junctions else (opts.paths or site.paths_file),
            len(rules.conflicts),
            sum(c.yields is not None for c in rules.conflicts),
        )
    inbox: BoundedQueue[bytes] = BoundedQueue(opts.queue)
    rejected: Counter[str] = Counter()
    latency: deque[float] = deque(maxlen=1000)
    tick_times = TickTimes()
    instance = instance_id()

    trackers: set[str] = set()  # tracker instances holding a token
    last_seq = -1
    restarts = 0
    # Time only moves forward: a tracks message not newer than the last one taken (sent twice
    # by a flaky link, replayed, overtaken on the way) is dropped and counted, so no risk is
    # counted twice and no pair goes back in time. A tracker that (re)declares its token
    # starts afresh: its clock is the one that counts from then on.
    last_t: float | None = None
    stale = 0

    def on_tracks(sample: zenoh.Sample) -> None:
        inbox.put(sample.payload.to_bytes())

    signals_in: BoundedQueue[bytes] = BoundedQueue(256)

    def on_signal(sample: zenoh.Sample) -> None:
        signals_in.put(sample.payload.to_bytes())

    def on_tracker_alive(sample: zenoh.Sample) -> None:
        nonlocal last_t
        inst = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            if inst not in trackers:
                last_t = None
            trackers.add(inst)
        else:
            trackers.discard(inst)

    with open_session(opts.zenoh) as session:
        token = session.liveliness().declare_token(keys.alive("collision", instance))
        pubs: dict[str, Any] = {}
        status_pub = session.declare_publisher(keys.status_of("collision", instance))
        sub = session.declare_subscriber(keys.tracks, on_tracks)
        signal_sub = session.declare_subscriber(keys.signal(), on_signal)
        alive_sub = session.liveliness().declare_subscriber(
            keys.alive("tracker", "**"), on_tracker_alive, history=True
        )
        log.info("collision service for site %s", site.site)
        published, ticks, last_status, last_tracker = 0, 0, 0.0, ""
        alarms, alarmed = 0, set()  # alarm onsets (a pair becoming an alarm), pairs alarmed now
        heartbeat = Heartbeat()
        while not stop.is_set():
            heartbeat.beat()
            while (raw := signals_in.get(timeout=0.0)) is not None:
                try:
                    sig = decode_signal(raw)
                except MessageError as e:
                    rejected["signal"] += 1
                    log.warning("rejected a signal message: %s", e)
                    continue
                stage.set_signal(sig.tls, sig.state, sig.t)
            payload = inbox.get(timeout=0.1)
            if payload is not None:
                try:
                    msg: TracksMessage = decode_tracks(payload)
                except MessageError as e:
                    rejected[e.field.split("[")[0].split(".")[0] or "payload"] += 1
                    log.warning("rejected a tracks message: %s", e)
                    continue
                if last_t is not None and msg.t <= last_t:
                    stale += 1
                    continue
                last_t = msg.t
                t0 = time.perf_counter()
                try:
                    out, _ = stage.step(msg)
                except Exception:  # a bug on odd input must not stop the site: skip the tick
                    rejected["tick_error"] += 1
                    log.exception("tracks seq %d: the collision test failed; skipped", msg.seq)
                    continue
                ticks += 1
                if msg.seq <= last_seq:
                    restarts += 1
                    log.info("tracks seq went back (%d -> %d): a new tracker", last_seq, msg.seq)
                last_seq = msg.seq
                # Capture to publish, per tick (a tick with no risk publishes nothing but
                # is just as late).
                tick_latency = time.time() - msg.t
                for m in out:
                    pub = pubs.get(m.zone)
                    if pub is None:
                        pub = pubs[m.zone] = collision_publisher(
                            session, keys.collision(m.zone), opts.cache
                        )
                    pub.put(encode(m))
                    published += 1
                    pair = (m.zone, m.ids)
                    if m.alarm and pair not in alarmed:
                        alarms += 1
                        alarmed.add(pair)
                    elif not m.alarm:
                        alarmed.discard(pair)
                latency.append(time.time() - msg.t if out else tick_latency)
                tick_times.add(time.perf_counter() - t0)
            tracker = "up" if trackers else "down"
            # Once a second, and at once when the tracker comes or goes.
            if time.time() - last_status >= opts.status_period_s or tracker != last_tracker:
                last_status, last_tracker = time.time(), tracker
                lat = np.asarray(latency) * 1e3 if latency else np.zeros(1)
                status_pub.put(
                    encode(
                        StatusMessage(
                            t=last_status,
                            service="collision",
                            instance=instance,
                            info={"tracker": tracker},
                            counts={
                                "ticks": ticks,
                                "tracker_restarts": restarts,
                                "stale": stale,
                                "published": published,
                                "alarms": alarms,
                                "dropped": inbox.dropped,
                                "queued": len(inbox),
                                "queue_high": inbox.high_water,
                                "rejected": sum(rejected.values()),
                                **{f"rejected_{k}": v for k, v in rejected.items()},
                                "latency_ms_p50": max(0, int(np.percentile(lat, 50))),
                                "latency_ms_p99": max(0, int(np.percentile(lat, 99))),
                                "latency_us_p50": max(0, int(1000 * np.percentile(lat, 50))),
                                "latency_us_p99": max(0, int(1000 * np.percentile(lat, 99))),
                                "latency_n": len(latency),
                                **tick_times.counts(),
                            },
                        )
                    )
                )
        sub.undeclare()
        signal_sub.undeclare()
        alive_sub.undeclare()
        for p in pubs.values():
            p.undeclare()
        token.undeclare()
    return 0


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("collision", help="collision probabilities from tracks")
    add_site_argument(p)
    p.add_argument(
        "--paths", type=Path, default=None, help="path map with the rules (default: the site's)"
    )
    p.add_argument(
        "--cache",
        type=int,
        default=CACHE_SAMPLES,
        help="collision messages kept per zone for a restarted logger to recover "
        f"(default {CACHE_SAMPLES}: a minute at 20 ticks a second)",
    )
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    opts = CollisionOptions(
        site=args.site, zenoh=ZenohOptions.from_args(args), paths=args.paths, cache=args.cache
    )
    stop = StopFlag().install()
    return run_collision(opts, stop)
