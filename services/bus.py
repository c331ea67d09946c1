"""Zenoh plumbing shared by every service: session options, key space, bounded queues, stop
signals and liveliness.

Every service takes ``--connect``, ``--listen``, ``--mode``, ``--zenoh-config`` and
``--lease-ms`` (and the same from ``VTWIN_ZENOH_CONNECT``, ``VTWIN_ZENOH_LISTEN``,
``VTWIN_ZENOH_MODE``, ``VTWIN_ZENOH_CONFIG``, ``VTWIN_ZENOH_LEASE_MS``), read in ``main()``,
never at import. A config file's endpoints stand unless ``--connect``/``--listen`` are given.
User/password authentication: ``VTWIN_ZENOH_USER`` and ``VTWIN_ZENOH_PASSWORD_FILE`` (a file,
so the password is in no config, command line or environment listing); TLS through the config
file (see deploy/zenoh/*-tls.json5). Callbacks only put samples into a
:class:`BoundedQueue` (drop-oldest, counted); the work happens on the service's own thread, so a
slow step never blocks Zenoh's threads.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import signal
import socket
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np
import zenoh

__all__ = [
    "DEFAULT_ROUTER",
    "BoundedQueue",
    "Heartbeat",
    "TickTimes",
    "Interrupted",
    "Keys",
    "StopFlag",
    "ZenohOptions",
    "add_site_argument",
    "add_zenoh_arguments",
    "instance_id",
    "open_session",
    "port_in_use",
    "tcp_address",
    "wait_for_services",
]

log = logging.getLogger("vtwin.bus")

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
ENV = {
    "connect": "VTWIN_ZENOH_CONNECT",
    "listen": "VTWIN_ZENOH_LISTEN",
    "mode": "VTWIN_ZENOH_MODE",
    "config": "VTWIN_ZENOH_CONFIG",
    "lease_ms": "VTWIN_ZENOH_LEASE_MS",
    "user": "VTWIN_ZENOH_USER",
    "password_file": "VTWIN_ZENOH_PASSWORD_FILE",
    "health_file": "VTWIN_HEALTH_FILE",
}
# A session that stops answering (SIGSTOP, a cut cable) is declared gone after this long, its
# liveliness tokens with it. Zenoh's default is 10 s; the tracker must stop waiting for a
# camera within about a second. Keep-alives go out 4 times per lease.
DEFAULT_LEASE_MS = 1000
T = TypeVar("T")


@dataclass(frozen=True)
class ZenohOptions:
    """How a service joins the Zenoh network."""

    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ()
    config_file: Path | None = None
    lease_ms: int = DEFAULT_LEASE_MS
    user: str | None = None  # zenoh user/password authentication, with password_file
    password_file: Path | None = None
    # A router's: its users' ``name:password`` file, and its access control block (JSON).
    users_file: Path | None = None
    access_control: str | None = None

    def __post_init__(self) -> None:
        if not 100 <= self.lease_ms <= 600_000:
            raise ValueError(f"zenoh lease must be 100..600000 ms, got {self.lease_ms}")
        if self.mode not in ("client", "peer", "router"):
            raise ValueError(f"zenoh mode must be client, peer or router, got {self.mode!r}")
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise ValueError(f"zenoh endpoint {ep!r} must look like tcp/127.0.0.1:7447")
        if (self.user is None) != (self.password_file is None):
            raise ValueError(
                f"zenoh authentication needs both {ENV['user']} and {ENV['password_file']}"
            )

    @classmethod
    def from_args(
        cls, args: argparse.Namespace, env: Mapping[str, str] | None = None, mode: str = "client"
    ) -> ZenohOptions:
        """Command-line options first, then environment variables, then defaults."""
        env = os.environ if env is None else env

        def pick(name: str) -> str | None:
            v = getattr(args, f"zenoh_{name}", None)
            return v if v is not None else env.get(ENV[name]) or None

        def endpoints(v: str | None) -> tuple[str, ...] | None:
            if v is None:
                return None
            return tuple(e.strip() for e in v.split(",") if e.strip())

        m = pick("mode") or mode
        connect = endpoints(pick("connect"))
        listen = endpoints(pick("listen"))
        cfg = pick("config")
        # Without --connect, a config file's own endpoints stand; else the local default.
        default_connect = () if m == "router" or cfg else (DEFAULT_ROUTER,)
        user = env.get(ENV["user"]) or None
        pw_file = env.get(ENV["password_file"]) or None
        lease = pick("lease_ms")
        try:
            lease_ms = int(lease) if lease is not None else DEFAULT_LEASE_MS
        except ValueError:
            raise ValueError(
                f"zenoh lease must be an integer of milliseconds, got {lease!r}"
            ) from None
        return cls(
            mode=m,
            connect=connect if connect is not None else default_connect,
            listen=listen if listen is not None else (),
            config_file=Path(cfg) if cfg else None,
            lease_ms=lease_ms,
            user=user,
            password_file=Path(pw_file) if pw_file else None,
        )

    def to_config(self) -> zenoh.Config:
        if self.config_file is not None:
            if not self.config_file.is_file():
                raise ValueError(f"{self.config_file}: zenoh config file not found")
            try:
                cfg = zenoh.Config.from_file(str(self.config_file))
            except Exception as e:  # zenoh raises ZError with the parser's message
                raise ValueError(f"{self.config_file}: not a valid zenoh config ({e})") from None
        else:
            cfg = zenoh.Config()
            # Docker networks have no multicast; every deployment names its router.
            cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.mode != "router":
            # Retry the router forever instead of failing when it is not up yet.
            cfg.insert_json5("connect/timeout_ms", "-1")
            cfg.insert_json5("connect/exit_on_failure", "false")
        cfg.insert_json5("transport/link/tx/lease", str(self.lease_ms))
        if self.user is not None and self.password_file is not None:
            try:
                password = self.password_file.read_text().strip()
            except OSError as e:
                raise ValueError(
                    f"{self.password_file}: cannot read the zenoh password ({e})"
                ) from None
            if not password:
                raise ValueError(f"{self.password_file}: the zenoh password file is empty")
            cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        if self.users_file is not None:
            if not self.users_file.is_file():
                raise ValueError(f"{self.users_file}: zenoh users file not found")
            cfg.insert_json5(
                "transport/auth/usrpwd/dictionary_file", json.dumps(str(self.users_file))
            )
        if self.access_control is not None:
            cfg.insert_json5("access_control", self.access_control)
        # Advanced publishers' caches and the logger's natural key need timestamps.
        cfg.insert_json5("timestamping/enabled", "true")
        return cfg


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """``--connect``, ``--listen``, ``--mode``, ``--zenoh-config`` (env vars as fallbacks)."""
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--connect",
        dest="zenoh_connect",
        default=None,
        help=f"router endpoints, comma separated (${ENV['connect']}; default {DEFAULT_ROUTER})",
    )
    g.add_argument(
        "--listen",
        dest="zenoh_listen",
        default=None,
        help=f"endpoints to listen on, comma separated (${ENV['listen']})",
    )
    g.add_argument(
        "--mode",
        dest="zenoh_mode",
        default=None,
        choices=("client", "peer", "router"),
        help=f"zenoh session mode (${ENV['mode']}; default client)",
    )
    g.add_argument(
        "--zenoh-config",
        dest="zenoh_config",
        default=None,
        help=f"a zenoh JSON5 config file, for TLS, auth and the rest (${ENV['config']})",
    )
    g.add_argument(
        "--lease-ms",
        dest="zenoh_lease_ms",
        default=None,
        help=f"declare this session gone after this many ms of silence (${ENV['lease_ms']};"
        f" default {DEFAULT_LEASE_MS})",
    )


def add_site_argument(parser: argparse.ArgumentParser, required: bool = True) -> None:
    """``--site site.yaml``, from ``$VTWIN_SITE`` when not given (read when the parser is
    built, in ``main()``)."""
    env = os.environ.get("VTWIN_SITE") or None
    parser.add_argument(
        "--site",
        type=Path,
        default=env,
        required=required and env is None,
        help="site.yaml ($VTWIN_SITE)",
    )


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM while waiting for the router: the command stops (exit status 130,
    as for Ctrl-C anywhere else)."""


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``tcp/HOST:PORT`` or ``tls/HOST:PORT`` endpoint, else None; a
    wildcard host is loopback (where a local client reaches it)."""
    proto, _, addr = endpoint.partition("/")
    if proto not in ("tcp", "tls"):
        return None
    host, _, port = addr.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    if host in ("0.0.0.0", "::", "localhost"):
        host = "127.0.0.1"
    try:
        return host, int(port.split("#")[0].split("?")[0])
    except ValueError:
        return None


def port_in_use(endpoint: str) -> bool:
    """Whether something already listens on a TCP endpoint this process wants to listen on."""
    addr = tcp_address(endpoint)
    if addr is None:
        return False
    host = endpoint.partition("/")[2].rpartition(":")[0].strip("[]") or "0.0.0.0"
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, addr[1]))
        except OSError:
            return True
    return False


def _reachable(endpoints: Sequence[str]) -> bool:
    for ep in endpoints:
        addr = tcp_address(ep)
        if addr is None:
            return True  # not TCP (a config's own transport): let Zenoh try
        try:
            with socket.create_connection(addr, timeout=0.5):
                return True
        except OSError:
            continue
    return False


_STOP: StopFlag | None = None  # the process's flag, once a command installs one


def open_session(
    opts: ZenohOptions,
    stop: StopFlag | None = None,
    wait_s: float | None = None,
    say_after_s: float = 1.0,
) -> zenoh.Session:
    """Open a session (close it, or use it in ``with``: an unclosed session hangs at exit).

    A client or peer that names TCP endpoints first waits until one accepts connections,
    saying once on stderr what it waits for ("is `vtwin router` or `vtwin up` running?"), and
    says so too when something there accepts connections but does not answer as a router.
    ``stop`` (default: the flag the command installed) ends the wait with :class:`Interrupted`;
    ``wait_s`` gives up with RuntimeError (the one-shot tools' ``--timeout``).
    """
    zenoh.try_init_log_from_env()
    stop = stop or _STOP
    cfg = opts.to_config()
    t0 = time.monotonic()
    told = False
    where = ", ".join(opts.connect)

    def waited(what: str) -> None:
        nonlocal told
        if stop is not None and stop.is_set():
            raise Interrupted(f"stopped while waiting for {what}")
        elapsed = time.monotonic() - t0
        if wait_s is not None and elapsed > wait_s:
            raise RuntimeError(
                f"no answer from the router at {where} within {wait_s:g} s: is `vtwin router` "
                "or `vtwin up` running, and is that its address (--connect)?"
            )
        if not told and elapsed > say_after_s:
            told = True
            print(f"vtwin: waiting for {what} (Ctrl-C stops)", file=sys.stderr, flush=True)

    if opts.mode != "router" and opts.connect and opts.config_file is None:
        while not _reachable(opts.connect):
            waited(f"the router at {where}: is `vtwin router` or `vtwin up` running?")
            time.sleep(0.2)
    result: list[Any] = []

    def opener() -> None:
        try:
            result.append(zenoh.open(cfg))
        except Exception as e:  # zenoh's own error, handed to the caller
            result.append(e)

    th = threading.Thread(target=opener, name="zenoh-open", daemon=True)
    th.start()
    told = False
    while th.is_alive():
        th.join(0.2)
        if th.is_alive():
            waited(
                f"a Zenoh answer from {where or 'its endpoints'}: something accepts "
                "connections there; if it is not a vtwin router, another program holds the port"
            )
    if isinstance(result[0], Exception):
        raise result[0]
    session: zenoh.Session = result[0]
    return session


@dataclass(frozen=True)
class Keys:
    """The key space of one site (see docs/design.md)."""

    site: str

    def detections(self, cam: str = "*") -> str:
        return f"vtwin/{self.site}/cam/{cam}/detections"

    @property
    def tracks(self) -> str:
        return f"vtwin/{self.site}/tracks"

    def collision(self, zone: str = "*") -> str:
        return f"vtwin/{self.site}/zone/{zone}/collision"

    def signal(self, tls: str = "*") -> str:
        return f"vtwin/{self.site}/signal/{tls}"

    @property
    def status(self) -> str:
        return f"vtwin/{self.site}/status"

    def status_of(self, service: str, instance: str) -> str:
        return f"vtwin/{self.site}/status/{service}/{instance}"

    def alive(self, service: str = "*", instance: str = "**") -> str:
        return f"vtwin/{self.site}/alive/{service}/{instance}"

    @property
    def log(self) -> str:
        return f"vtwin/{self.site}/log/collision"


def instance_id() -> str:
    """A short id for this process, unique enough among a site's services."""
    return f"{os.getpid()}-{uuid.uuid4().hex[:6]}"


class BoundedQueue(Generic[T]):
    """A thread-safe FIFO of at most ``capacity`` items that drops the *oldest* when full.

    ``put`` never blocks (it runs on Zenoh's callback threads); ``dropped`` counts what fell out,
    ``high_water`` is the most it ever held.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._items: collections.deque[T] = collections.deque()
        self._cond = threading.Condition()
        self.put_count = 0
        self.dropped = 0
        self.high_water = 0

    def put(self, item: T) -> None:
        with self._cond:
            if len(self._items) >= self.capacity:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.put_count += 1
            self.high_water = max(self.high_water, len(self._items))
            self._cond.notify()

    def get(self, timeout: float | None = None) -> T | None:
        """The oldest item, waiting up to ``timeout`` seconds; None if there was none."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            if not self._items:
                return None
            return self._items.popleft()

    def drain(self) -> list[T]:
        with self._cond:
            out = list(self._items)
            self._items.clear()
            return out

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


@dataclass
class StopFlag:
    """Set by SIGTERM/SIGINT (installed in the main thread), checked by service loops."""

    event: threading.Event = field(default_factory=threading.Event)

    def install(self) -> StopFlag:
        """Handle SIGTERM and SIGINT by setting this flag; it also ends a wait for the router
        in :func:`open_session`."""
        global _STOP

        def handler(signum: int, _frame: Any) -> None:
            log.info("signal %s: stopping", signal.Signals(signum).name)
            self.event.set()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
        _STOP = self
        return self

    def is_set(self) -> bool:
        return self.event.is_set()

    def set(self) -> None:
        self.event.set()

    def wait(self, timeout: float) -> bool:
        return self.event.wait(timeout)


class TickTimes:
    """How long a service spends on each tick (the last ``n``), for its status counts."""

    def __init__(self, n: int = 1000) -> None:
        self._s: deque[float] = deque(maxlen=n)

    def add(self, seconds: float) -> None:
        self._s.append(seconds)

    def counts(self) -> dict[str, int]:
        """``tick_us_p50`` and ``tick_us_p99`` (0 before the first tick)."""
        if not self._s:
            return {"tick_us_p50": 0, "tick_us_p99": 0}
        us = np.asarray(self._s) * 1e6
        return {
            "tick_us_p50": int(np.percentile(us, 50)),
            "tick_us_p99": int(np.percentile(us, 99)),
        }


class Heartbeat:
    """Touches ``$VTWIN_HEALTH_FILE`` (if set) at most once a second from a service's main
    loop, so a container healthcheck can tell a live loop from a hung one by the file's age."""

    def __init__(self, path: str | None = None, period_s: float = 1.0) -> None:
        chosen = path or os.environ.get(ENV["health_file"])
        self.path = Path(chosen) if chosen else None
        self.period_s = period_s
        self._last = 0.0

    def beat(self) -> None:
        now = time.time()
        if self.path is None or now - self._last < self.period_s:
            return
        self._last = now
        try:
            self.path.touch()
        except OSError as e:  # a health file we cannot write must not stop the service
            log.warning("cannot touch health file %s: %s", self.path, e)
            self.path = None


def liveliness_names(session: zenoh.Session, key: str, timeout: float = 1.0) -> list[str]:
    """Key expressions of the liveliness tokens alive now under ``key``."""
    out = []
    for reply in session.liveliness().get(key, timeout=timeout):
        if reply.ok is not None:
            out.append(str(reply.ok.key_expr))
    return sorted(out)


def wait_for_services(
    session: zenoh.Session, keys: Keys, services: tuple[str, ...], timeout: float = 30.0
) -> None:
    """Return once every one of ``services`` holds a liveliness token of the site."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        names = liveliness_names(session, keys.alive("*", "**"))
        have = {n.split("/")[3] for n in names if len(n.split("/")) > 3}
        if all(s in have for s in services):
            return
        time.sleep(0.2)
    raise RuntimeError(f"services {services} did not come up within {timeout:.0f} s")
