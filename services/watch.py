"""``vtwin watch`` (a live table of collision messages) and the clients that keep what a
site publishes: the status board ``vtwin up`` prints, and :class:`Recorder` (every tracks and
collision message with its arrival time, for the demo and the tests)."""

from __future__ import annotations

import argparse
import sys
import threading
import time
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
    "Recorder",
    "StatusBoard",
    "StatusStore",
    "add_parser",
    "collision_row",
    "run",
    "watch",
]


class StatusStore:
    """The latest status of every service instance of a site (fed by a status subscriber)."""

    def __init__(self, site: str) -> None:
        self.site = site
        self._latest: dict[tuple[str, str], StatusMessage] = {}
        self._lock = threading.Lock()

    @property
    def keyexpr(self) -> str:
        return f"vtwin/{self.site}/status/**"

    def on_status(self, sample: zenoh.Sample) -> None:
        try:
            st = decode_status(sample.payload.to_bytes())
        except MessageError:
            return
        with self._lock:
            self._latest[(st.service, st.instance)] = st

    def statuses(self) -> list[StatusMessage]:
        with self._lock:
            return sorted(self._latest.values(), key=lambda s: (s.service, s.instance))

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
                down = [c for c, v in st.cams.items() if v not in ("up", "stalled", "waiting")]
                c = st.counts
                parts.append(
                    f"tracker{stale}: cams up {','.join(up) or '-'} down {','.join(down) or '-'}"
                    + (f" stalled/waiting {','.join(stalled)}" if stalled else "")
                    + f" ticks {c.get('ticks', 0)} late {c.get('late', 0)}"
                    f" dropped {c.get('dropped', 0)} rejected {c.get('rejected', 0)}"
                )
            elif st.service == "collision":
                c = st.counts
                parts.append(
                    f"collision{stale}: {c.get('published', 0)} msgs, latency p50"
                    f" {c.get('latency_ms_p50', 0)} ms p99 {c.get('latency_ms_p99', 0)} ms"
                )
            elif st.service == "logger":
                parts.append(f"logger{stale}: {st.counts.get('stored', 0)} stored")
            elif st.service == "detector":
                cam = next(iter(st.cams), "?")
                parts.append(
                    f"{cam}: {st.counts.get('published', 0)} frames"
                    f" ({st.counts.get('dropped', 0)} dropped)"
                )
        return " | ".join(parts) or "waiting for status..."


def collision_row(m: CollisionMessage, key: str) -> str:
    """One collision message as ``vtwin watch`` prints it: capture time, zone, pair, ``p``,
    seconds to the meeting, the conflict kind and who must yield when the service says, the
    key, and ``!`` on an alarm (the collision service's alarm rule; ``p >= 0.5`` from a
    service that does not say)."""
    pair = f"{m.ids[0]}-{m.ids[1]}"
    alarm = m.alarm if m.alarm is not None else m.p >= 0.5
    kind = m.kind or ""
    if m.yields is not None:
        kind += f" ({m.yields} yields)"
    return f"{m.t:15.2f} {m.zone:>8} {pair:>11} {m.p:5.2f} {m.in_s:5.2f} {kind:>20}  {key}" + (
        " !" if alarm else ""
    )


def watch(
    keyexpr: str, opts: ZenohOptions, stop: StopFlag, out: TextIO = sys.stdout, limit: int = 0
) -> int:
    """Print one row per message on ``keyexpr`` until stopped (or ``limit`` rows)."""
    q: BoundedQueue[tuple[str, bytes]] = BoundedQueue(10_000)
    with open_session(opts) as session:
        session.declare_subscriber(
            keyexpr, lambda s: q.put((str(s.key_expr), s.payload.to_bytes()))
        )
        print(f"{'capture time':>15} {'zone':>8} {'pair':>11} {'p':>5} {'in s':>5}  key", file=out)
        rows = 0
        while not stop.is_set():
            item = q.get(timeout=0.2)
            if item is None:
                continue
            key, payload = item
            try:
                m = decode_collision(payload)
            except MessageError as e:
                print(f"{'':>15} rejected message on {key}: {e}", file=out)
                continue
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
    p = sub.add_parser("watch", help="print collision messages as they come")
    p.add_argument("keyexpr", nargs="?", default="vtwin/**/collision")
    p.add_argument("--limit", type=int, default=0, help="stop after N messages")
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    stop = StopFlag().install()
    return watch(args.keyexpr, ZenohOptions.from_args(args), stop, limit=args.limit)
