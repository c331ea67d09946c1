"""A new user's first minutes without a router: every tool says where it connects and that it
waits, stops on Ctrl-C or SIGTERM while it waits (start-up included), the one-shot tools give
up after their timeout, and a port already taken is one line."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.helpers import REPO, vtwin
from tests.integration.conftest import free_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.realtime]


def _start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "vtwin.cli", *args],
        cwd=REPO,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _stderr_until(proc: subprocess.Popen[str], text: str, timeout: float = 30.0) -> str:
    """Lines of stderr up to the first that holds ``text``."""
    assert proc.stderr is not None
    seen: list[str] = []
    done = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            seen.append(line)
            if text in line:
                done.set()
                return

    threading.Thread(target=read, daemon=True).start()
    assert done.wait(timeout), f"no {text!r} on stderr: {''.join(seen)}"
    return "".join(seen)


def _end(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    for f in (proc.stdout, proc.stderr):
        if f is not None:
            f.close()


class _NotZenoh:
    """A TCP listener that accepts connections and never answers (another program)."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.endpoint = f"tcp/127.0.0.1:{self.sock.getsockname()[1]}"
        self.conns: list[socket.socket] = []
        self._stop = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        self.sock.settimeout(0.2)
        while not self._stop:
            try:
                self.conns.append(self.sock.accept()[0])
            except OSError:
                continue

    def close(self) -> None:
        self._stop = True
        for c in self.conns:
            c.close()
        self.sock.close()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("listener", ["nothing", "not zenoh"])
def test_watch_says_it_waits_and_stops_on_a_signal(sig: signal.Signals, listener: str) -> None:
    other = _NotZenoh() if listener == "not zenoh" else None
    endpoint = other.endpoint if other else free_endpoint()
    proc = _start("watch", "--connect", endpoint)
    try:
        said = _stderr_until(proc, "waiting for")
        assert endpoint in said
        if other is None:
            assert "is `vtwin router` or `vtwin up` running?" in said
        else:
            assert "another program holds the port" in said
        t0 = time.monotonic()
        proc.send_signal(sig)
        proc.wait(timeout=10)
        stopped_s = time.monotonic() - t0
    finally:
        _end(proc)
        if other is not None:
            other.close()
    assert proc.returncode == 130
    print(f"{sig.name} with {listener} listening: stopped after {stopped_s:.2f} s")


def test_every_service_stops_on_sigterm_while_waiting(tmp_path: Path) -> None:
    """The long-running services wait for the router without a word of Zenoh's and end on
    SIGTERM, during start-up as later."""
    site = REPO / "deploy" / "example-site" / "site.yaml"
    endpoint = free_endpoint()
    procs = {
        "logger": _start("logger", "--site", str(site), "--db", str(tmp_path / "l.sqlite"),
                         "--connect", endpoint),
        "collision": _start("collision", "--site", str(site), "--connect", endpoint),
    }  # fmt: skip
    try:
        for name, p in procs.items():
            if p.poll() is not None:  # a bad argument would end it at once: say which
                _, err = p.communicate()
                pytest.fail(f"{name} ended before waiting: {err}")
            _stderr_until(p, "waiting for the router")
            p.send_signal(signal.SIGTERM)
        for p in procs.values():
            p.wait(timeout=10)
            assert p.returncode == 130
    finally:
        for p in procs.values():
            _end(p)


def test_history_gives_up_after_its_timeout() -> None:
    endpoint = free_endpoint()
    res = vtwin("history", "--connect", endpoint, "--timeout", "2")
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert lines[0].startswith(f"vtwin: waiting for the router at {endpoint}")
    assert lines[-1].startswith("vtwin history: error: no answer from the router at")
    assert "Traceback" not in res.stderr and len(lines) == 2


def test_a_port_in_use_is_one_line() -> None:
    taken = _NotZenoh()
    try:
        res = vtwin("router", "--listen", taken.endpoint)
    finally:
        taken.close()
    assert res.returncode == 1
    assert res.stderr.strip().splitlines() == [
        f"vtwin router: error: {taken.endpoint} is already in use (another vtwin router, or "
        "`vtwin up`, which starts its own?): stop that, or listen elsewhere with --listen "
        "tcp/127.0.0.1:PORT"
    ]


def test_up_on_a_port_in_use_starts_nothing(bus_suite: Path) -> None:
    taken = _NotZenoh()
    try:
        res = vtwin(
            "up",
            "--site",
            str(bus_suite / "site.yaml"),
            "--sources",
            str(bus_suite / "s000"),
            "--listen",
            taken.endpoint,
            "--exit-when-done",
        )
    finally:
        taken.close()
    assert res.returncode == 1
    assert f"vtwin up: error: {taken.endpoint} is already in use" in res.stderr
    assert "Traceback" not in res.stderr and "router" not in res.stdout
