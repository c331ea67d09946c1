"""``vtwin signals``: a traffic-signal feed on ``vtwin/<site>/signal/<tls>``, replayed from a
twin scenario's truth beside its videos, as a real controller feed would publish it.

Frame ``k`` of a file replay is stamped ``start + k / fps`` by the detectors (``--start-at``);
each signal change at frame ``k`` is published with that same capture time, so the collision
service applies it from the tick of that frame on (:meth:`vtwin.common.pipeline.CollisionStage.
set_signal`), however fast the videos are replayed. The whole timeline is sent again every
``--period`` seconds, so a collision service that starts or restarts later still gets it (the
stage ignores states it already has). A real controller publishes :class:`vtwin.common.
messages.SignalMessage` itself; this command is for replays.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from vtwin.common.messages import SignalMessage, encode
from vtwin.common.site import SiteConfig
from vtwin.services.bus import (
    Keys,
    StopFlag,
    ZenohOptions,
    add_site_argument,
    add_zenoh_arguments,
    open_session,
)

__all__ = ["SignalsOptions", "add_parser", "run", "run_signals", "send", "timeline"]

log = logging.getLogger("vtwin.signals")


@dataclass(frozen=True)
class SignalsOptions:
    site: Path
    truth: Path
    zenoh: ZenohOptions
    start_at: float
    period_s: float = 2.0
    once: bool = False


def timeline(truth: Path, start_at: float) -> list[SignalMessage]:
    """Every signal change of a scenario's truth file as messages stamped like its frames."""
    from vtwin.twin.truth import ScenarioTruth

    changes = ScenarioTruth.load(truth).signal_changes()
    return [SignalMessage(start_at + t, tls, st, nxt) for t, tls, st, nxt in changes]


def send(session: zenoh.Session, keys: Keys, msgs: Sequence[SignalMessage]) -> None:
    """Publish a signal timeline on ``session`` (each message on its light's key)."""
    for m in msgs:
        session.put(keys.signal(m.tls), encode(m))


def run_signals(opts: SignalsOptions, stop: StopFlag | None = None) -> int:
    stop = stop or StopFlag()
    site = SiteConfig.load(opts.site)
    keys = Keys(site.site)
    msgs = timeline(opts.truth, opts.start_at)
    if not msgs:
        log.info("%s: no traffic signals in this scenario; nothing to publish", opts.truth)
        return 0
    lights = len({m.tls for m in msgs})
    with open_session(opts.zenoh) as session:
        log.info(
            "signal feed for site %s: %d change(s) of %d light(s)", site.site, len(msgs), lights
        )
        while True:
            send(session, keys, msgs)
            if opts.once or stop.wait(opts.period_s):
                break
    return 0


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("signals", help="replay a twin scenario's traffic-signal states on the bus")
    add_site_argument(p)
    p.add_argument("--truth", type=Path, required=True, help="the scenario's truth.msgpack")
    p.add_argument(
        "--start-at", type=float, required=True, help="epoch time of frame 0 (as the detectors)"
    )
    p.add_argument("--period", type=float, default=2.0, help="seconds between re-sends")
    p.add_argument("--once", action="store_true", help="send the timeline once and exit")
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    stop = StopFlag().install()
    opts = SignalsOptions(
        site=args.site,
        truth=args.truth,
        zenoh=ZenohOptions.from_args(args),
        start_at=args.start_at,
        period_s=args.period,
        once=args.once,
    )
    return run_signals(opts, stop)
