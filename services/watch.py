"""``vtwin watch`` (a live table of collision messages), ``vtwin history`` (the logger's
queryable) and the status board ``vtwin up`` prints."""

from __future__ import annotations

import sys
import threading
import time
from typing import Any, TextIO

import msgpack
import zenoh

from common.messages import MessageError, StatusMessage, decode_collision, decode_status
from services.bus import BoundedQueue, StopFlag, ZenohOptions, open_session

__all__ = ["StatusBoard", "StatusStore", "query_history", "watch"]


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
            pair = f"{m.ids[0]}-{m.ids[1]}"
            flag = " !" if m.p >= 0.5 else ""
            print(
                f"{m.t:15.2f} {m.zone:>8} {pair:>11} {m.p:5.2f} {m.in_s:5.2f}  {key}{flag}",
                file=out,
                flush=True,
            )
            rows += 1
            if limit and rows >= limit:
                break
    return 0


def query_history(
    site: str, opts: ZenohOptions, params: dict[str, str], timeout: float = 10.0
) -> list[dict[str, Any]]:
    """Rows of the logger's history of ``site`` (raises RuntimeError if none answers)."""
    selector = f"vtwin/{site}/log/collision"
    if params:
        selector += "?" + ";".join(f"{k}={v}" for k, v in params.items())
    rows: list[dict[str, Any]] = []
    with open_session(opts) as session:
        got = False
        for reply in session.get(selector, timeout=timeout):
            if reply.ok is None:
                err = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else "?"
                raise RuntimeError(f"history query refused: {err}")
            got = True
            doc = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
            rows.extend(doc.get("rows", []))
        if not got:
            raise RuntimeError(f"no logger answered {selector} within {timeout:.0f} s")
    return rows
