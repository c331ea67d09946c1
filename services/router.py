"""``vtwin router``: a Zenoh router session the services connect to (default
``tcp/127.0.0.1:7447``; ``--listen tcp/0.0.0.0:7447`` in a container)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import socket
import time
from pathlib import Path

from vtwin.services.bus import (
    DEFAULT_ROUTER,
    Heartbeat,
    StopFlag,
    ZenohOptions,
    add_zenoh_arguments,
    open_session,
    port_in_use,
    tcp_address,
)

__all__ = ["add_parser", "run", "run_router", "wait_for_endpoint"]

log = logging.getLogger("vtwin.router")


def run_router(opts: ZenohOptions, stop: StopFlag | None = None) -> int:
    stop = stop or StopFlag()
    if not opts.listen and opts.config_file is None:
        opts = dataclasses.replace(opts, listen=(DEFAULT_ROUTER,))
    for ep in opts.listen:
        if port_in_use(ep):
            raise RuntimeError(
                f"{ep} is already in use (another vtwin router, or `vtwin up`, which starts "
                "its own?): stop that, or listen elsewhere with --listen tcp/127.0.0.1:PORT"
            )
    with open_session(opts):
        log.info("zenoh router listening on %s", ", ".join(opts.listen) or "its config's endpoints")
        heartbeat = Heartbeat()
        while not stop.wait(0.5):
            heartbeat.beat()
    return 0


def wait_for_endpoint(endpoint: str, timeout: float = 10.0) -> bool:
    """True once a TCP endpoint ``tcp/HOST:PORT`` accepts connections (within ``timeout``)."""
    addr = tcp_address(endpoint)
    if addr is None:
        time.sleep(0.5)
        return True
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            with socket.create_connection(addr, timeout=0.5):
                return True
        except OSError:
            time.sleep(0.1)
    return False


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("router", help="a Zenoh router for the services to connect to")
    p.add_argument(
        "--users",
        type=Path,
        default=None,
        help="user/password authentication: a file of name:password lines, one per client",
    )
    p.add_argument(
        "--access-control",
        type=Path,
        default=None,
        metavar="SITE",
        help="who may publish what, from this site file: each service and camera its own "
        "user (detector-<camera>, tracker, collision, logger, signals), everyone else may "
        "only read collision messages and status (needs --users or a config with usrpwd)",
    )
    p.add_argument(
        "--private-history",
        action="store_true",
        help="with --access-control: only the services may query the logger's history",
    )
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    opts = ZenohOptions.from_args(args, mode="router")
    if args.private_history and args.access_control is None:
        raise ValueError("--private-history needs --access-control SITE")
    if args.access_control is not None:
        from vtwin.common.site import SiteConfig
        from vtwin.services.access import access_control

        if args.users is None and opts.config_file is None:
            raise ValueError(
                "--access-control needs user names: give --users FILE (name:password lines) "
                "or a --zenoh-config with transport/auth/usrpwd"
            )
        site = SiteConfig.load(args.access_control)
        block = access_control(
            site.site, [c.id for c in site.cameras], public_history=not args.private_history
        )
        opts = dataclasses.replace(opts, access_control=json.dumps(block))
    if args.users is not None:
        opts = dataclasses.replace(opts, users_file=args.users)
    return run_router(opts, StopFlag().install())
