"""``vtwin watch`` (a live table of collision messages) and the clients that keep what a
site publishes: the status board ``vtwin up`` prints, and :class:`Recorder` (every tracks and
collision message with its arrival time, for the demo and the tests)."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path
from typing import TextIO

import zenoh

from vtwin.common.messages import (
    CollisionMessage,
    MessageError,
    StatusMessage,
    TracksMessage,
    decode_collision,
    decode_status,
    decode_tracks,
)
from vtwin.services.bus import (
    BoundedQueue,
    Keys,
    StopFlag,
    ZenohOptions,
    add_zenoh_arguments,
    open_session,
    wait_for_services,
)

__all__ = [
    "AlarmFilter",
    "Recorder",
    "StatusBoard",
    "StatusStore",
    "add_parser",
    "collision_row",
    "local_time",
    "run",
    "watch",
]


class StatusStore:
    """The latest status of every service instance of a site on each of its status keys (fed
    by a status subscriber): a detector process serving several cameras publishes one status
    per camera."""

    def __init__(self, site: str) -> None:
        self.site = site
        self._latest: dict[tuple[str, str, str], StatusMessage] = {}
        self._lock = threading.Lock()

    @property
    def keyexpr(self) -> str:
        return f"vtwin/{self.site}/status/**"

    def on_status(self, sample: zenoh.Sample) -> None:
        try:
            st = decode_status(sample.payload.to_bytes())
        except MessageError:
            return
        key = str(getattr(sample, "key_expr", ""))
        with self._lock:
            self._latest[(st.service, st.instance, key)] = st

    def statuses(self) -> list[StatusMessage]:
        with self._lock:
            return [self._latest[k] for k in sorted(self._latest)]

    def counts(self, service: str) -> dict[str, int]:
        """Counters summed over the instances of a service (latest status of each)."""
        out: dict[str, int] = {}
        for st in self.statuses():
            if st.service == service:
                for k, v in st.counts.items():
                    out[k] = out.get(k, 0) + v
        return out

    def forget(self, service: str) -> None:
        with self._lock:
            self._latest = {k: v for k, v in self._latest.items() if k[0] != service}


class StatusBoard(StatusStore):
    """A client session showing a site's status as one line (``vtwin up``)."""

    def __init__(self, site: str, connect: str) -> None:
        super().__init__(site)
        self._opts = ZenohOptions("client", (connect,))
        self._session: zenoh.Session | None = None

    def __enter__(self) -> StatusBoard:
        self._session = open_session(self._opts)
        self._session.declare_subscriber(self.keyexpr, self.on_status)
        return self

    def __exit__(self, *_exc: object) -> None:
        if self._session is not None:
            self._session.close()

    @property
    def session(self) -> zenoh.Session:
        """The open session (``vtwin up`` replays a scenario's signal feed on it)."""
        assert self._session is not None, "use StatusBoard in a with block"
        return self._session

    def line(self) -> str:
        parts = []
        for st in self.statuses():
            age = time.time() - st.t
            stale = " (stale)" if age > 5 else ""
            if st.service == "tracker":
                up = [c for c, v in st.cams.items() if v == "up"]
                stalled = [c for c, v in st.cams.items() if v in ("stalled", "waiting")]
                clock = [c for c, v in st.cams.items() if v == "clock"]
                down = [c for c, v in st.cams.items() if v == "down"]
                # Clocks off by more than a tick (50 ms), whether corrected or not.
                off = [f"{c} {o:+.2f}s" for c, o in sorted(st.offsets.items()) if abs(o) > 0.05]
                c = st.counts
                parts.append(
                    f"tracker{stale}: cams up {','.join(up) or '-'} down {','.join(down) or '-'}"
                    + (f" stalled/waiting {','.join(stalled)}" if stalled else "")
                    + (f" clock too far off {','.join(clock)}" if clock else "")
                    + (f" clocks {', '.join(off)}" if off else "")
                    + f" ticks {c.get('ticks', 0)} late {c.get('late', 0)}"
                    f" dropped {c.get('dropped', 0)} rejected {c.get('rejected', 0)}"
                )
            elif st.service == "collision":
                c = st.counts
                parts.append(
                    f"collision{stale}: {c.get('alarms', 0)} alarm(s), {c.get('published', 0)}"
                    " msgs, latency p50"
                    f" {c.get('latency_ms_p50', 0)} ms p99 {c.get('latency_ms_p99', 0)} ms"
                )
            elif st.service == "logger":
                disk = st.info.get("disk")
                parts.append(
                    f"logger{stale}: {st.counts.get('stored', 0)} stored"
                    + (f" DISK: {disk}, {st.counts.get('held', 0)} held" if disk else "")
                    + (f", {st.counts['lost']} lost" if st.counts.get("lost") else "")
                )
            elif st.service == "detector":
                cam = next(iter(st.cams), "?")
                parts.append(
                    f"{cam}: {st.counts.get('published', 0)} frames"
                    f" ({st.counts.get('dropped', 0)} dropped)"
                )
        return " | ".join(parts) or "waiting for status..."


def _is_alarm(m: CollisionMessage) -> bool:
    """The collision service's alarm rule; ``p >= 0.5`` from a service that does not say."""
    return m.alarm if m.alarm is not None else m.p >= 0.5


def local_time(t: float) -> str:
    """Capture time as local wall-clock time to the hundredth, ``HH:MM:SS.ss``."""
    return time.strftime("%H:%M:%S", time.localtime(t)) + f".{int(t * 100) % 100:02d}"


def collision_row(m: CollisionMessage, key: str) -> str:
    """One collision message as ``vtwin watch`` prints it: local capture time, zone, pair,
    ``p``, seconds to the meeting, the conflict kind and who must yield when the service says,
    the key, and ``!`` on an alarm (the collision service's alarm rule; ``p >= 0.5`` from a
    service that does not say)."""
    pair = f"{m.ids[0]}-{m.ids[1]}"
    kind = m.kind or ""
    if m.yields is not None:
        kind += f" ({m.yields} yields)"
    return (
        f"{local_time(m.t):>11} {m.zone:>8} {pair:>11} {m.p:5.2f} {m.in_s:5.2f} {kind:>20}  {key}"
        + (" !" if _is_alarm(m) else "")
    )


class AlarmFilter:
    """Which messages ``vtwin watch`` shows: a pair's risk from when its ``p`` reaches
    ``min_p`` (or the service calls it an alarm), and one ``clear`` when it falls back below."""

    def __init__(self, min_p: float) -> None:
        self.min_p = min_p
        self._shown: set[tuple[str, tuple[int, int]]] = set()

    def state(self, m: CollisionMessage) -> str | None:
        """``alarm``, ``risk`` (at or above ``min_p``, not an alarm), ``clear`` (first message
        below it after being shown) or None (not shown)."""
        pair = (m.zone, m.ids)
        if _is_alarm(m) or m.p >= self.min_p:
            self._shown.add(pair)
            return "alarm" if _is_alarm(m) else "risk"
        if pair in self._shown:
            self._shown.discard(pair)
            return "clear"
        return None


def watch(
    keyexpr: str,
    opts: ZenohOptions,
    stop: StopFlag,
    out: TextIO = sys.stdout,
    limit: int = 0,
    min_p: float = 0.5,
    as_json: bool = False,
) -> int:
    """Print the risks at or above ``min_p`` on ``keyexpr`` (and each one's clearing) until
    stopped, or ``limit`` rows; one JSON object per line with ``as_json``."""
    from vtwin.common.jsonio import dumps

    q: BoundedQueue[tuple[str, bytes]] = BoundedQueue(10_000)
    shown = AlarmFilter(min_p)
    with open_session(opts) as session:
        session.declare_subscriber(
            keyexpr, lambda s: q.put((str(s.key_expr), s.payload.to_bytes()))
        )
        print(
            f"vtwin watch: {keyexpr} on {', '.join(opts.connect) or 'its config'}; risks with "
            f"p >= {min_p:g}, alarms marked !",
            file=sys.stderr,
            flush=True,
        )
        if not as_json:
            print(
                f"{'local time':>11} {'zone':>8} {'pair':>11} {'p':>5} {'in s':>5} "
                f"{'kind':>20}  key",
                file=out,
                flush=True,
            )
        rows = 0
        while not stop.is_set():
            item = q.get(timeout=0.2)
            if item is None:
                continue
            key, payload = item
            try:
                m = decode_collision(payload)
            except MessageError as e:
                print(f"vtwin watch: rejected message on {key}: {e}", file=sys.stderr)
                continue
            state = shown.state(m)
            if state is None:
                continue
            if as_json:
                doc = {
                    "t": m.t,
                    "local": local_time(m.t),
                    "zone": m.zone,
                    "ids": list(m.ids),
                    "p": m.p,
                    "in_s": m.in_s,
                    "kind": m.kind,
                    "yields": m.yields,
                    "alarm": _is_alarm(m),
                    "state": state,
                    "key": key,
                }
                print(dumps(doc), file=out, flush=True)
            elif state == "clear":
                pair = f"{m.ids[0]}-{m.ids[1]}"
                print(
                    f"{local_time(m.t):>11} {m.zone:>8} {pair:>11} clear {'':>32}  {key}",
                    file=out,
                    flush=True,
                )
            else:
                print(collision_row(m, key), file=out, flush=True)
            rows += 1
            if limit and rows >= limit:
                break
    return 0


class Recorder:
    """A client that keeps every tracks and collision message of a site, with arrival times."""

    def __init__(self, site: str, connect: str | ZenohOptions) -> None:
        self.keys = Keys(site)
        self.opts = (
            connect if isinstance(connect, ZenohOptions) else ZenohOptions("client", (connect,))
        )
        self.tracks: list[tuple[float, TracksMessage]] = []
        self.collisions: list[tuple[float, CollisionMessage]] = []
        self.rejected = 0
        self.status = StatusStore(site)
        self._lock = threading.Lock()
        self._session: zenoh.Session | None = None

    def __enter__(self) -> Recorder:
        self._session = open_session(self.opts)
        self._session.declare_subscriber(self.keys.tracks, self._on_tracks)
        self._session.declare_subscriber(self.keys.collision("*"), self._on_collision)
        self._session.declare_subscriber(self.status.keyexpr, self.status.on_status)
        return self

    def __exit__(self, *_exc: object) -> None:
        if self._session is not None:
            self._session.close()

    @property
    def session(self) -> zenoh.Session:
        assert self._session is not None
        return self._session

    def _on_tracks(self, sample: zenoh.Sample) -> None:
        # Decoding is quick next to the 50 ms between ticks; a recording client may do it here.
        try:
            m = decode_tracks(sample.payload.to_bytes())
        except MessageError:
            self.rejected += 1
            return
        with self._lock:
            self.tracks.append((time.time(), m))

    def _on_collision(self, sample: zenoh.Sample) -> None:
        try:
            m = decode_collision(sample.payload.to_bytes())
        except MessageError:
            self.rejected += 1
            return
        with self._lock:
            self.collisions.append((time.time(), m))

    def counts(self) -> tuple[int, int]:
        """How many tracks and collision messages are held now."""
        with self._lock:
            return len(self.tracks), len(self.collisions)

    def collisions_since(self, n: int) -> list[tuple[float, CollisionMessage]]:
        """The collision messages held after the first ``n``."""
        with self._lock:
            return self.collisions[n:]

    def take(
        self,
    ) -> tuple[list[tuple[float, TracksMessage]], list[tuple[float, CollisionMessage]]]:
        """Everything held, which is then forgotten."""
        with self._lock:
            out = (self.tracks, self.collisions)
            self.tracks, self.collisions = [], []
            return out

    def wait_for_services(self, services: tuple[str, ...], timeout: float = 30.0) -> None:
        wait_for_services(self.session, self.keys, services, timeout)


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "watch",
        help="print collision risks and alarms as they come",
    )
    p.add_argument("keyexpr", nargs="?", default="vtwin/**/collision", help="key expression")
    p.add_argument(
        "--min-p",
        type=float,
        default=None,
        help="show risks from this p (default: the --site's alarm threshold, else 0.5)",
    )
    p.add_argument("--site", type=Path, default=None, help="site file, for its alarm threshold")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--limit", type=int, default=0, help="stop after N rows (0: never)")
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from vtwin.common.site import SiteConfig

    stop = StopFlag().install()
    min_p = args.min_p
    if min_p is None:
        min_p = SiteConfig.load(args.site).thresholds.alarm_p if args.site else 0.5
    if not 0.0 <= min_p <= 1.0:
        raise ValueError(f"--min-p must be in 0..1, got {min_p}")
    return watch(
        args.keyexpr,
        ZenohOptions.from_args(args),
        stop,
        limit=args.limit,
        min_p=min_p,
        as_json=args.json,
    )
