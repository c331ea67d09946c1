"""Who may publish what: the router's access control from the site file (``vtwin router
--users FILE --access-control SITE``), every service with its own credentials, the whole
pipeline on the demo's collision scenario; forged messages from a detector's and a viewer's
credentials never reach the tracker, the collision service or the logger."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.integration.conftest import detector_log_counts, free_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.faults, pytest.mark.realtime]

FORGED = (900, 901)  # track ids no real vehicle gets in a 12 s scenario


def _credentials(tmp_path: Path, users: list[str]) -> tuple[Path, dict[str, Path]]:
    """The router's users file and one password file per user."""
    lines, files = [], {}
    for u in users:
        files[u] = tmp_path / f"{u}.password"
        files[u].write_text(f"secret-of-{u}\n")
        lines.append(f"{u}:secret-of-{u}")
    (tmp_path / "users").write_text("\n".join(lines) + "\n")
    return tmp_path / "users", files


def test_each_service_publishes_only_its_own_and_forgeries_are_refused(
    bus_suite: Path, tmp_path: Path
) -> None:
    from vtwin.common.messages import (
        CollisionMessage,
        DetectionsMessage,
        TrackMessage,
        TracksMessage,
        decode_collision,
        decode_status,
        encode,
    )
    from vtwin.services.access import service_users
    from vtwin.services.bus import ZenohOptions, open_session
    from vtwin.services.history import query_history
    from vtwin.services.router import wait_for_endpoint
    from vtwin.services.up import ProcessGroup, child_env

    manifest = json.loads((bus_suite / "manifest.json").read_text())
    info = next(s for s in manifest["scenarios"] if s["label"] == "collision")
    site = str(bus_suite / "site.yaml")
    cams = [f"cam{k}" for k in range(1, 5)]
    users_file, pw = _credentials(tmp_path, [*service_users(cams), "viewer"])
    endpoint = free_endpoint()
    group = ProcessGroup(child_env(endpoint), tmp_path / "logs")

    def as_user(user: str) -> dict[str, str]:
        return {"VTWIN_ZENOH_USER": user, "VTWIN_ZENOH_PASSWORD_FILE": str(pw[user])}

    def client(user: str) -> ZenohOptions:
        return ZenohOptions("client", (endpoint,), user=user, password_file=pw[user])

    got: list[Any] = []
    statuses: dict[str, Any] = {}
    try:
        group.start(
            "router",
            ["router", "--listen", endpoint, "--users", str(users_file), "--access-control", site],
        )
        assert wait_for_endpoint(endpoint, 15)
        group.start("logger", ["logger", "--site", site, "--db", str(tmp_path / "log.sqlite")],
                    env=as_user("logger"))  # fmt: skip
        for svc in ("collision", "tracker"):
            group.start(svc, [svc, "--site", site], env=as_user(svc))
        with (
            open_session(client("viewer")) as viewer,
            open_session(client("detector-cam1")) as forger,
        ):
            viewer.declare_subscriber(
                "vtwin/**/collision", lambda s: got.append(decode_collision(s.payload.to_bytes()))
            )
            viewer.declare_subscriber(
                "vtwin/twin/status/**",
                lambda s: statuses.__setitem__(
                    (st := decode_status(s.payload.to_bytes())).service, st
                ),
            )
            deadline = time.time() + 30
            while not {"tracker", "collision", "logger"} <= set(statuses):
                assert time.time() < deadline, f"services not up under ACL: {sorted(statuses)}"
                time.sleep(0.2)
            start_at = time.time() + 5.0
            for cam in cams:
                group.start(
                    f"detector-{cam}",
                    ["detector", "--site", site, "--camera", cam, "--source",
                     str(bus_suite / info["id"] / f"{cam}.mp4"), "--start-at", f"{start_at:.3f}",
                     "--replay-speed", "0.5", "--queue", "60"],
                    role="detector", env=as_user(f"detector-{cam}"),
                )  # fmt: skip
            while time.time() < start_at + 4.0:
                time.sleep(0.1)
            # Forgeries, with valid payloads, from a detector's and a viewer's credentials.
            now = time.time()
            forged_col = CollisionMessage(now, FORGED, 0.99, 1, 1, ("x", "y"), (0, 0), 0.5, "A")
            forged_tracks = TracksMessage(
                10**9, now + 3600, 3.0,
                (TrackMessage(FORGED[0], (0.0, 0.0), 10.0, 0.0, ("cam1",), ()),),
            )  # fmt: skip
            forged_det = DetectionsMessage(
                "cam2", 5, now, (1280, 720), np.array([[1, 2, 30, 40, 0.9, 0]])
            )
            for s in (forger, viewer):
                s.put("vtwin/twin/zone/A/collision", encode(forged_col))
                s.put("vtwin/twin/tracks", encode(forged_tracks))
                s.put("vtwin/twin/cam/cam2/detections", encode(forged_det))
                s.put("vtwin/twin/status", encode(statuses["tracker"]))
            deadline = time.time() + 120
            while group.running("detector"):
                assert time.time() < deadline, "the detectors did not finish"
                time.sleep(0.2)
            time.sleep(3.0)
            rows = query_history("twin", client("viewer"), {})
    finally:
        group.stop_all()
    published = statuses["collision"].counts["published"]
    tracker = statuses["tracker"].counts
    real = [m for m in got if m.ids != FORGED]
    # The pipeline works under access control: every collision message reached the viewer
    # and the logger, once; the tracker got every camera's frames and nothing more.
    assert published > 0 and len(real) == published, (published, len(got))
    assert len(rows) == published and all(tuple(r["ids"]) != FORGED for r in rows)
    sent, _ = detector_log_counts(tmp_path / "logs")
    assert tracker["received"] == sent and tracker["rejected"] == 0, (sent, tracker)
    # The forged tracks (far in the future) would have made every real tick after them stale.
    assert statuses["collision"].counts.get("stale", 0) == 0, statuses["collision"].counts
    # Only the viewer's own session saw its own forged collision (Zenoh delivers a session's
    # publications to its own subscribers); the detector's never arrived anywhere.
    assert sum(m.ids == FORGED for m in got) == 1
    print(
        f"under access control: {published} collision messages published = {len(real)} "
        f"received by a viewer = {len(rows)} stored; forged: 0 of 8 reached a service"
    )
