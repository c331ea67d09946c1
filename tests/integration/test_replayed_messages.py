"""A flaky link's messages, published straight onto a real bus: detections arriving twice and
out of order at the tracker, an old tracks message replayed to the collision service. Neither
service counts anything twice or goes back in time; each counts what it dropped."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.integration.conftest import free_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.realtime]


def _status(rec: Any, service: str, after: float) -> Any:
    sts = [s for s in rec.status.statuses() if s.service == service and s.t > after]
    return max(sts, key=lambda s: s.t) if sts else None


def _until(what: str, cond: Any, timeout: float = 20.0) -> None:
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout:
            raise AssertionError(f"{what}: not within {timeout:.0f} s")
        time.sleep(0.05)


def test_duplicated_reordered_and_replayed_messages_are_dropped_and_counted(
    bus_suite: Path, tmp_path: Path
) -> None:
    from vtwin.common.messages import DetectionsMessage, TracksMessage, encode
    from vtwin.services.bus import Keys, instance_id
    from vtwin.services.router import wait_for_endpoint
    from vtwin.services.up import ProcessGroup, child_env
    from vtwin.services.watch import Recorder

    endpoint = free_endpoint()
    site = str(bus_suite / "site.yaml")
    keys = Keys("twin")
    group = ProcessGroup(child_env(endpoint), tmp_path / "logs")
    try:
        group.start("router", ["router", "--listen", endpoint])
        assert wait_for_endpoint(endpoint, 15)
        group.start("collision", ["collision", "--site", site])
        # A long wait for slow cameras: on a loaded machine a slot must not time out between
        # its frames (they come over one link, in the order sent).
        group.start("tracker", ["tracker", "--site", site, "--max-wait-ms", "3000"])
        with Recorder("twin", endpoint) as rec:
            rec.wait_for_services(("tracker", "collision"))
            s = rec.session
            inst = instance_id()
            cams = ["cam1", "cam2", "cam3", "cam4"]
            tokens = [
                s.liveliness().declare_token(keys.alive("detector", f"{c}/{inst}")) for c in cams
            ]
            pubs = {c: s.declare_publisher(keys.detections(c)) for c in cams}
            box = np.array([[600.0, 300.0, 680.0, 350.0, 0.9, 0.0]])

            def det(cam: str, t: float, seq: int) -> bytes:
                return encode(DetectionsMessage(cam, seq, t, (1280, 720), box))

            # The tracker waits for every camera it knows to be alive before it makes a tick.
            _until(
                "the tracker sees the four cameras alive",
                lambda: (
                    (st := _status(rec, "tracker", 0.0)) is not None
                    and all(st.cams.get(c) == "waiting" for c in cams)
                ),
            )
            t0 = (round(time.time() / 0.05) + 10) * 0.05  # a slot's centre, 0.5 s ahead
            # Slot of t0 (50 ms slots): cam1's frame, the same frame again, then an older frame
            # of the same slot overtaken on the way; then the other cameras complete the slot.
            pubs["cam1"].put(det("cam1", t0, 10))
            pubs["cam1"].put(det("cam1", t0, 10))
            pubs["cam1"].put(det("cam1", t0 - 0.01, 9))
            for c in cams[1:]:
                pubs[c].put(det(c, t0, 10))
            _until("the tick of the first slot", lambda: len(rec.tracks) >= 1)
            pubs["cam1"].put(det("cam1", t0, 10))  # once more, after its slot was emitted
            for k in range(1, 4):  # three more complete slots
                for c in cams:
                    pubs[c].put(det(c, t0 + 0.05 * k, 10 + k))
            _until("four ticks", lambda: len(rec.tracks) >= 4)
            sent_at = time.time()
            _until(
                "the tracker's counts",
                lambda: (
                    (st := _status(rec, "tracker", sent_at)) is not None and st.counts["ticks"] >= 4
                ),
            )
            trk = _status(rec, "tracker", sent_at).counts
            seqs = [m.seq for _, m in rec.tracks]
            times = [m.t for _, m in rec.tracks]

            # The collision service: a tracks message sent twice, then an old one replayed.
            tp = s.declare_publisher(keys.tracks)
            base = time.time() + 100.0  # later than any tick the tracker sent

            def tracks(seq: int, t: float) -> bytes:
                return encode(TracksMessage(seq, t, 3.0, ()))

            # First the collision service takes the tracker's four ticks.
            _until(
                "the collision service's first ticks",
                lambda: (
                    (st := _status(rec, "collision", sent_at)) is not None
                    and st.counts["ticks"] >= 4
                ),
            )
            before = _status(rec, "collision", sent_at).counts
            for seq, t in (
                (1000, base),
                (1000, base),
                (1001, base + 0.05),
                (1000, base),
                (1002, base + 0.1),
            ):
                tp.put(tracks(seq, t))
            sent_at = time.time()
            _until(
                "the collision service's counts",
                lambda: (
                    (st := _status(rec, "collision", sent_at)) is not None
                    and st.counts["ticks"] + st.counts["stale"]
                    >= before["ticks"] + before["stale"] + 5
                ),
            )
            col = _status(rec, "collision", sent_at).counts
            for t in tokens:
                t.undeclare()
    finally:
        group.stop_all()
    # Tracker: one frame of cam1 used for its slot, the duplicate and the overtaken one stale,
    # the one after the slot late; ticks in order, once each.
    assert trk["stale"] == 2, trk
    assert trk["late"] >= 1, trk
    assert trk["ticks"] == len(seqs) == 4, (trk, seqs)
    assert seqs == sorted(seqs) and times == sorted(times) and len(set(times)) == 4
    # Collision service: the repeated and the replayed message dropped, the others taken.
    assert col["ticks"] - before["ticks"] == 3, col
    assert col["stale"] - before["stale"] == 2, col
