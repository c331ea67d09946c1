"""The logger's disk: full, or its database locked by another process. The logger runs in its
own mount namespace on a small tmpfs that this test fills and empties (needs root and
``unshare``/``nsenter``; skipped with the reason otherwise); nothing is left mounted when its
process ends. Every message published is stored once when the disk is back."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from tests.integration.conftest import free_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.faults, pytest.mark.realtime]

REPO = Path(__file__).resolve().parents[2]
# How long the disk stays full and the database locked (the note's run: 60 s).
FAULT_S = float(os.environ.get("VTWIN_TEST_DISK_FAULT_S", "3"))


def _namespaces_or_skip() -> None:
    if os.geteuid() != 0 or not (shutil.which("unshare") and shutil.which("nsenter")):
        pytest.skip("needs root, unshare and nsenter (a mount namespace with its own tmpfs)")


@contextmanager
def logger_on_small_disk(
    site: Path, disk: Path, endpoint: str, mb: int, *args: str
) -> Iterator[Any]:
    """A router, and a logger whose ``disk`` folder is a tmpfs of ``mb`` MiB in the logger's
    own mount namespace; yields the logger's process. Stops both by PID."""
    from vtwin.services.router import wait_for_endpoint

    disk.mkdir()
    cli = [sys.executable, "-m", "vtwin.cli"]
    router = subprocess.Popen([*cli, "router", "--listen", endpoint], cwd=REPO)
    logger = None
    try:
        assert wait_for_endpoint(endpoint, 15)
        logger = subprocess.Popen(
            ["unshare", "-m", "--propagation", "private", "sh", "-c",
             f'mount -t tmpfs -o size={mb}m vtwin-test "{disk}" && exec "$@"', "sh",
             *cli, "logger", "--db", str(disk / "log.sqlite"), "--site", str(site),
             "--connect", endpoint, *args],
            cwd=REPO, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        yield logger
    finally:
        for p in (logger, router):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=15)


def _in_logger_ns(logger: Any, *cmd: str, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["nsenter", "-t", str(logger.pid), "-m", "--", *cmd], text=True, capture_output=True, **kw
    )


def test_a_full_disk_and_a_locked_database_lose_nothing_and_store_nothing_twice(
    bus_suite: Path, tmp_path: Path
) -> None:
    _namespaces_or_skip()
    from vtwin.common.messages import CollisionMessage, encode
    from vtwin.services.bus import ZenohOptions
    from vtwin.services.history import query_history
    from vtwin.services.watch import Recorder

    endpoint = free_endpoint()
    disk = tmp_path / "disk"
    key = "vtwin/twin/zone/A/collision"
    t0 = 1_800_000_000.0
    published: list[float] = []

    def publish(rec: Any, n: int, rate_hz: float = 100.0) -> None:
        for _ in range(n):
            t = t0 + 0.05 * len(published)
            msg = CollisionMessage(t, (1, 2), 0.7, 4, 2, ("a", "b"), (1.0, 2.0), 1.5, "A")
            rec.session.put(key, encode(msg))
            published.append(t)
            time.sleep(1.0 / rate_hz)

    def logger_status(rec: Any) -> Any:
        sts = [s for s in rec.status.statuses() if s.service == "logger"]
        return sts[-1] if sts else None

    def until(what: str, cond: Any, timeout: float = 20.0) -> None:
        deadline = time.time() + timeout
        while not cond():
            assert time.time() < deadline, f"{what}: not within {timeout:.0f} s"
            time.sleep(0.1)

    def stored(rec: Any) -> int:
        st = logger_status(rec)
        return -1 if st is None else st.counts.get("stored", 0)

    seen: dict[str, Any] = {}
    with logger_on_small_disk(bus_suite / "site.yaml", disk, endpoint, mb=8) as logger:
        with Recorder("twin", endpoint) as rec:
            rec.wait_for_services(("logger",))
            publish(rec, 100)
            until("the first 100 stored", lambda: stored(rec) == 100)

            # The disk fills (another program's file takes every free block).
            full = _in_logger_ns(logger, "sh", "-c", f'cat /dev/zero > "{disk}/filler"')
            assert "No space left" in full.stderr, full.stderr
            t_full = time.time()
            while time.time() - t_full < FAULT_S:
                publish(rec, 20)  # about 2000 rows a minute that cannot be written
            until("the logger says the disk is full", lambda: "disk" in logger_status(rec).info)
            seen["full"] = logger_status(rec)
            _in_logger_ns(logger, "rm", f"{disk}/filler", check=True)
            until("everything stored once the disk has room", lambda: stored(rec) == len(published))
            seen["after_full"] = logger_status(rec)

            # Another process holds the database's write lock.
            locker = subprocess.Popen(
                ["nsenter", "-t", str(logger.pid), "-m", "--", sys.executable, "-c",
                 "import sqlite3, sys, time\n"
                 f"db = sqlite3.connect({str(disk / 'log.sqlite')!r}, isolation_level=None)\n"
                 "db.execute('BEGIN EXCLUSIVE'); print('locked', flush=True)\n"
                 f"time.sleep({FAULT_S + 2.0}); db.execute('COMMIT')"],
                stdout=subprocess.PIPE, text=True,
            )  # fmt: skip
            try:
                assert locker.stdout is not None and locker.stdout.readline().strip() == "locked"
                publish(rec, 50)
                until("the logger says the database is locked",
                      lambda: "locked" in logger_status(rec).info.get("disk", ""))  # fmt: skip
                seen["locked"] = logger_status(rec)
            finally:
                locker.wait(timeout=FAULT_S + 30)
                assert locker.stdout is not None
                locker.stdout.close()
            until("everything stored once the lock is gone", lambda: stored(rec) == len(published))
            # A message recovery delivers twice is stored once.
            rec.session.put(key, encode(CollisionMessage(
                published[5], (1, 2), 0.7, 4, 2, ("a", "b"), (1.0, 2.0), 1.5, "A")))  # fmt: skip
            time.sleep(1.5)
            seen["end"] = logger_status(rec)
            rows = query_history("twin", ZenohOptions("client", (endpoint,)), {"limit": "100000"})
        logger.send_signal(signal.SIGTERM)
        _, err = logger.communicate(timeout=15)

    assert seen["full"].info["disk"] == "database or disk is full", seen["full"]
    assert seen["full"].counts["held"] > 0
    assert seen["locked"].info["disk"] == "database is locked"
    end = seen["end"].counts
    assert end["lost"] == 0 and end["held"] == 0 and end["disk_errors"] >= 2, end
    assert "disk" not in seen["end"].info
    assert sorted(r["t"] for r in rows) == published  # every one, once, nothing else
    assert end["stored"] == len(published) and end["received"] == len(published) + 1, end
    assert "cannot write (database or disk is full); holding what arrives" in err, err
    assert "writable again after" in err and "(0 lost)" in err
    print(
        f"disk full {FAULT_S:.0f} s: {seen['full'].counts['held_high']} rows held at most; "
        f"lock {FAULT_S + 2:.0f} s; published {len(published)} (+1 twice), stored "
        f"{end['stored']}, rows {len(rows)}, lost {end['lost']}, write errors "
        f"{end['disk_errors']}"
    )


def test_what_the_disk_cannot_take_is_held_up_to_the_bound_and_the_rest_counted_lost(
    bus_suite: Path, tmp_path: Path
) -> None:
    """``--hold 50``: 120 messages while the disk is full; the newest 50 are stored once it
    has room, 70 are counted lost, and the log says so."""
    _namespaces_or_skip()
    from vtwin.common.messages import CollisionMessage, encode
    from vtwin.services.watch import Recorder

    endpoint = free_endpoint()
    disk = tmp_path / "disk"
    with logger_on_small_disk(bus_suite / "site.yaml", disk, endpoint, 8, "--hold", "50") as lg:
        with Recorder("twin", endpoint) as rec:
            rec.wait_for_services(("logger",))
            _in_logger_ns(lg, "sh", "-c", f'cat /dev/zero > "{disk}/filler"')
            for k in range(400):  # enough that SQLite's last free pages are used up
                msg = CollisionMessage(1e9 + k, (1, 2), 0.7, 4, 2, ("a", "b"), (0, 0), 1.5, "A")
                rec.session.put("vtwin/twin/zone/A/collision", encode(msg))
                time.sleep(0.005)
            deadline = time.time() + 20
            while time.time() < deadline:
                st = [s for s in rec.status.statuses() if s.service == "logger"]
                if st and st[-1].counts.get("lost", 0) > 0 and "disk" in st[-1].info:
                    break
                time.sleep(0.1)
            _in_logger_ns(lg, "rm", f"{disk}/filler", check=True)
            time.sleep(2.5)
            end = [s for s in rec.status.statuses() if s.service == "logger"][-1].counts
        lg.send_signal(signal.SIGTERM)
        _, err = lg.communicate(timeout=15)
    assert end["lost"] > 0 and end["held"] == 0 and end["held_high"] == 50, end
    assert end["stored"] + end["lost"] == 400, end
    assert f"held rows stored ({end['lost']} lost)" in err, err


def test_a_database_that_cannot_be_opened_is_one_clear_error(tmp_path: Path) -> None:
    """A read-only file system at start: one line naming the file, exit 1."""
    _namespaces_or_skip()
    disk = tmp_path / "ro"
    disk.mkdir()
    res = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "sh", "-c",
         f'mount -t tmpfs -o size=1m,ro vtwin-test "{disk}" && exec "$@"', "sh",
         sys.executable, "-m", "vtwin.cli", "logger", "--db", str(disk / "log.sqlite"),
         "--connect", free_endpoint()],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 1, res.stderr
    assert f"{disk / 'log.sqlite'}: cannot open the collision database" in res.stderr
    assert "Traceback" not in res.stderr
