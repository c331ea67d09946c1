"""``vtwin logger --db FILE``: every collision message, stored once, and a history queryable.

An AdvancedSubscriber on ``vtwin/**/collision`` with history (late-joining publishers'
caches are read) and recovery (heartbeat miss detection) gets every message even across a
logger or router restart; the callback only enqueues. A writer thread commits in batches to
SQLite in WAL mode; the natural key ``(site, zone, t, a, b)`` drops duplicates, which
recovery produces by design. Only this process writes the database.

A disk that fills, turns read-only or a database another process keeps locked does not stop
it: the rows a write could not store are held in memory (``--hold`` rows at most; beyond, the
oldest are dropped and counted ``lost``) and written again every ``retry_s``; status says so
(``info.disk``: the error; counts ``held``, ``lost``, ``disk_errors``) and so does its log,
once when it starts and once when the held rows are stored. A database it cannot open at
start is an error (one line, exit 1).

History: ``vtwin/<site>/log/collision?since=T;until=T;pair=A,B;limit=N`` answers one reply,
a msgpack map ``{v: 1, rows: [collision message maps + "site"], truncated: bool}``, in time
order.
"""

from __future__ import annotations

import argparse
import logging
import os
import sqlite3
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import zenoh
import zenoh.ext as zext

from vtwin.common.messages import (
    CollisionMessage,
    MessageError,
    StatusMessage,
    decode_collision,
    encode,
)
from vtwin.common.site import SiteConfig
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
    "DEFAULT_DB",
    "CollisionLog",
    "LoggerOptions",
    "add_parser",
    "parse_history_parameters",
    "run",
    "run_logger",
]

log = logging.getLogger("vtwin.logger")

SCHEMA = """
CREATE TABLE IF NOT EXISTS collision (
    site TEXT NOT NULL, zone TEXT NOT NULL, t REAL NOT NULL, a INTEGER NOT NULL,
    b INTEGER NOT NULL, p REAL NOT NULL, n_comb INTEGER NOT NULL, n_col INTEGER NOT NULL,
    path_a TEXT NOT NULL, path_b TEXT NOT NULL, x REAL NOT NULL, y REAL NOT NULL,
    in_s REAL NOT NULL, received REAL NOT NULL,
    UNIQUE (site, zone, t, a, b)
);
CREATE INDEX IF NOT EXISTS collision_time ON collision (site, t);
"""
# Columns added since the first schema (optional message fields); a file made before gets
# them on open, NULL in its old rows.
ADDED_COLUMNS = (("kind", "TEXT"), ("yields", "INTEGER"), ("alarm", "INTEGER"))
COLUMNS = (
    "site, zone, t, a, b, p, n_comb, n_col, path_a, path_b, x, y, in_s, received, "
    "kind, yields, alarm"
)
HISTORY_LIMIT = 100_000


DEFAULT_DB = Path("vtwin-collisions.sqlite")


@dataclass(frozen=True)
class LoggerOptions:
    db: Path
    zenoh: ZenohOptions
    site: str = "_all"  # where its status and token go; it stores every site's collisions
    batch: int = 500
    flush_s: float = 0.1
    queue: int = 200_000
    status_period_s: float = 1.0
    hold: int = 100_000  # rows held while the database cannot be written
    retry_s: float = 1.0  # how often a failed write is tried again


class CollisionLog:
    """The SQLite file: schema, batched idempotent inserts, history queries."""

    def __init__(self, file: Path, busy_s: float = 0.5) -> None:
        """Open (or make) the file; RuntimeError names it when that fails. A write waits at
        most ``busy_s`` for another process's lock."""
        file.parent.mkdir(parents=True, exist_ok=True)
        self.file = file
        try:
            self.db = sqlite3.connect(str(file), check_same_thread=False, timeout=busy_s)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            self.db.executescript(SCHEMA)
            have = {r[1] for r in self.db.execute("PRAGMA table_info(collision)")}
            for name, kind in ADDED_COLUMNS:
                if name not in have:
                    self.db.execute(f"ALTER TABLE collision ADD COLUMN {name} {kind}")
            self.db.commit()
        except sqlite3.Error as e:
            raise RuntimeError(f"{file}: cannot open the collision database: {e}") from None
        self._lock = threading.Lock()

    def insert(self, rows: list[tuple[str, CollisionMessage, float]]) -> int:
        """Store ``(site, message, received)`` rows; returns how many were new. All or none:
        on ``sqlite3.Error`` (disk full, read-only, locked) nothing is stored."""
        with self._lock:
            try:
                return self._insert(rows)
            except sqlite3.Error:
                self.db.rollback()
                raise

    def _insert(self, rows: list[tuple[str, CollisionMessage, float]]) -> int:
        before = self.db.total_changes
        self.db.executemany(
            f"INSERT OR IGNORE INTO collision ({COLUMNS}) VALUES ({','.join('?' * 17)})",
            [
                (
                    site,
                    m.zone,
                    m.t,
                    m.ids[0],
                    m.ids[1],
                    m.p,
                    m.n_comb,
                    m.n_col,
                    m.paths[0],
                    m.paths[1],
                    m.at[0],
                    m.at[1],
                    m.in_s,
                    received,
                    m.kind,
                    m.yields,
                    None if m.alarm is None else int(m.alarm),
                )
                for site, m, received in rows
            ],
        )
        self.db.commit()
        return self.db.total_changes - before

    def history(
        self,
        site: str,
        since: float | None = None,
        until: float | None = None,
        pair: tuple[int, int] | None = None,
        limit: int = HISTORY_LIMIT,
    ) -> tuple[list[dict[str, Any]], bool]:
        """Rows of ``site`` in time order (as collision message maps), and whether truncated."""
        sql = f"SELECT {COLUMNS} FROM collision WHERE site = ?"
        args: list[Any] = [site]
        if since is not None:
            sql += " AND t >= ?"
            args.append(since)
        if until is not None:
            sql += " AND t <= ?"
            args.append(until)
        if pair is not None:
            sql += " AND a = ? AND b = ?"
            args.extend(sorted(pair))
        sql += " ORDER BY t, a, b LIMIT ?"
        args.append(limit + 1)
        with self._lock:
            rows = self.db.execute(sql, args).fetchall()
        out = [
            {
                "v": 1,
                "site": r[0],
                "zone": r[1],
                "t": r[2],
                "ids": [r[3], r[4]],
                "p": r[5],
                "n_comb": r[6],
                "n_col": r[7],
                "paths": [r[8], r[9]],
                "at": [r[10], r[11]],
                "in_s": r[12],
                **{
                    k: (bool(v) if k == "alarm" else v)
                    for k, v in zip(("kind", "yields", "alarm"), r[14:17], strict=True)
                    if v is not None
                },
            }
            for r in rows[:limit]
        ]
        return out, len(rows) > limit

    def count(self) -> int:
        with self._lock:
            return int(self.db.execute("SELECT COUNT(*) FROM collision").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self.db.close()


def parse_history_parameters(params: dict[str, str]) -> dict[str, Any]:
    """``since``, ``until`` (epoch seconds), ``pair`` (``A,B``), ``limit``; ValueError names
    the bad one."""
    out: dict[str, Any] = {}
    for name in ("since", "until"):
        if name in params:
            try:
                out[name] = float(params[name])
            except ValueError:
                raise ValueError(f"{name}: expected seconds, got {params[name]!r}") from None
    if "pair" in params:
        try:
            a, b = (int(x) for x in params["pair"].split(","))
        except ValueError:
            raise ValueError(f"pair: expected A,B track ids, got {params['pair']!r}") from None
        out["pair"] = (a, b)
    if "limit" in params:
        try:
            out["limit"] = max(1, min(HISTORY_LIMIT, int(params["limit"])))
        except ValueError:
            raise ValueError(f"limit: expected an integer, got {params['limit']!r}") from None
    unknown = set(params) - {"since", "until", "pair", "limit"}
    if unknown:
        raise ValueError(f"unknown parameter(s) {sorted(unknown)}; use since, until, pair, limit")
    return out


def selector_parameters(text: str) -> dict[str, str]:
    """``a=1;b=2`` as a dict (a parameter without ``=`` has the value ``""``)."""
    out: dict[str, str] = {}
    for part in text.split(";"):
        if part:
            k, _, v = part.partition("=")
            out[k] = v
    return out


def _site_of(key: str) -> str:
    # vtwin/<site>/zone/<zone>/collision
    parts = key.split("/")
    return parts[1] if len(parts) >= 2 else ""


def run_logger(opts: LoggerOptions, stop: StopFlag | None = None) -> int:
    stop = stop or StopFlag()
    store = CollisionLog(opts.db)
    inbox: BoundedQueue[tuple[str, bytes, float]] = BoundedQueue(opts.queue)
    queries: BoundedQueue[zenoh.Query] = BoundedQueue(256)
    rejected: Counter[str] = Counter()
    instance = instance_id()
    stored = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        inbox.put((str(sample.key_expr), sample.payload.to_bytes(), time.time()))

    def on_query(query: zenoh.Query) -> None:
        queries.put(query)

    def answer_queries() -> None:
        while not stop.is_set():
            q = queries.get(timeout=0.2)
            if q is None:
                continue
            with q:  # the query is answered (finalised) when the block ends
                try:
                    key = str(q.key_expr)
                    params = parse_history_parameters(selector_parameters(str(q.parameters)))
                    rows, truncated = store.history(_site_of(key), **params)
                    q.reply(key, msgpack.packb({"v": 1, "rows": rows, "truncated": truncated}))
                except ValueError as e:
                    q.reply_err(str(e).encode())
                except Exception as e:  # never let one query stop the answering thread
                    log.exception("history query failed")
                    q.reply_err(f"{type(e).__name__}: {e}".encode())

    with open_session(opts.zenoh) as session:
        keys = Keys(opts.site)
        token = session.liveliness().declare_token(keys.alive("logger", instance))
        status_pub = session.declare_publisher(keys.status_of("logger", instance))
        sub = zext.declare_advanced_subscriber(
            session,
            "vtwin/**/collision",
            on_sample,
            history=zext.HistoryConfig(detect_late_publishers=True),
            recovery=zext.RecoveryConfig(heartbeat=True, periodic_queries=None),
            subscriber_detection=True,
        )
        qable = session.declare_queryable("vtwin/*/log/collision", on_query)
        answerer = threading.Thread(target=answer_queries, name="history", daemon=True)
        answerer.start()
        log.info("logger: %s (%d rows already)", opts.db, store.count())
        last_flush, last_status = time.time(), 0.0
        batch: list[tuple[str, CollisionMessage, float]] = []
        disk_error: str | None = None  # why the last write failed; None: writing
        disk_since, retry_at, held_max = 0.0, 0.0, 0
        lost, disk_errors = 0, 0

        def bound() -> None:
            """While writes fail: at most ``hold`` rows, the newest; the rest counted lost."""
            nonlocal batch, lost, held_max
            if len(batch) > opts.hold:
                lost += len(batch) - opts.hold
                batch = batch[-opts.hold :]
            held_max = max(held_max, len(batch))

        def flush(final: bool = False) -> None:
            nonlocal batch, disk_error, disk_since, retry_at, disk_errors
            if not batch or (disk_error is not None and time.time() < retry_at and not final):
                return
            try:
                stored[0] += store.insert(batch)
            except sqlite3.Error as e:  # full, read-only, locked: hold the rows, try again
                disk_errors += 1
                retry_at = time.time() + opts.retry_s
                bound()
                if disk_error is None:
                    disk_since = time.time()
                    log.warning(
                        "%s: cannot write (%s); holding what arrives (at most %d rows), "
                        "trying again every %g s",
                        opts.db,
                        e,
                        opts.hold,
                        opts.retry_s,
                    )
                disk_error = str(e)
                return
            if disk_error is not None:
                log.info(
                    "%s: writable again after %.1f s: %d held rows stored (%d lost)",
                    opts.db,
                    time.time() - disk_since,
                    len(batch),
                    lost,
                )
                disk_error = None
            batch = []

        def accept(items: list[tuple[str, bytes, float]]) -> None:
            for key, payload, received in items:
                try:
                    batch.append((_site_of(key), decode_collision(payload), received))
                except MessageError as e:
                    rejected[e.field.split("[")[0] or "payload"] += 1
                    log.warning("rejected a collision message on %s: %s", key, e)

        heartbeat = Heartbeat()
        while True:
            heartbeat.beat()
            item = inbox.get(timeout=opts.flush_s)
            accept(([item] if item is not None else []) + inbox.drain())
            if disk_error is not None:
                bound()
            if len(batch) >= opts.batch or time.time() - last_flush >= opts.flush_s:
                flush()
                last_flush = time.time()
            if stop.is_set():
                accept(inbox.drain())  # what is still queued, then stop
                flush(final=True)
                if batch:
                    log.error(
                        "%s: stopping with %d received rows not stored (%s)",
                        opts.db,
                        len(batch),
                        disk_error,
                    )
                break
            if time.time() - last_status >= opts.status_period_s:
                last_status = time.time()
                status_pub.put(
                    encode(
                        StatusMessage(
                            t=last_status,
                            service="logger",
                            instance=instance,
                            counts={
                                "received": inbox.put_count,
                                "stored": stored[0],
                                "dropped": inbox.dropped,
                                "queued": len(inbox),
                                "queue_high": inbox.high_water,
                                "held": len(batch) if disk_error is not None else 0,
                                "held_high": held_max,
                                "lost": lost,
                                "disk_errors": disk_errors,
                                "rejected": sum(rejected.values()),
                                **{f"rejected_{k}": v for k, v in rejected.items()},
                            },
                            info={} if disk_error is None else {"disk": disk_error},
                        )
                    )
                )
        qable.undeclare()
        sub.undeclare()
        token.undeclare()
    answerer.join(timeout=1.0)
    store.close()
    return 0


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("logger", help="store collision messages in SQLite; serve history")
    p.add_argument(
        "--db",
        type=Path,
        default=Path(os.environ.get("VTWIN_DB") or DEFAULT_DB),
        help="SQLite file ($VTWIN_DB)",
    )
    p.add_argument(
        "--hold",
        type=int,
        default=LoggerOptions.hold,
        help="rows kept in memory while the database cannot be written (disk full, "
        "read-only, locked); beyond, the oldest are dropped and counted 'lost'",
    )
    add_site_argument(p, required=False)
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    stop = StopFlag().install()
    name = SiteConfig.load(args.site).site if args.site else LoggerOptions.site
    if args.hold < 1:
        raise ValueError(f"--hold must be at least 1 row, got {args.hold}")
    opts = LoggerOptions(db=args.db, zenoh=ZenohOptions.from_args(args), site=name, hold=args.hold)
    return run_logger(opts, stop)
