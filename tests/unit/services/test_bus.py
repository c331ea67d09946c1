"""Bus plumbing without a network: options, key space, the bounded queue, source lists."""

from __future__ import annotations

import argparse
from pathlib import Path
from types import SimpleNamespace

import pytest

from vtwin.services.bus import BoundedQueue, Keys, ZenohOptions, add_zenoh_arguments


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    return p.parse_args(argv)


def test_options_come_from_arguments_then_environment_then_defaults() -> None:
    env = {"VTWIN_ZENOH_CONNECT": "tcp/router:7447,tcp/backup:7447"}
    assert ZenohOptions.from_args(_args(), env).connect == ("tcp/router:7447", "tcp/backup:7447")
    got = ZenohOptions.from_args(_args("--connect", "tcp/127.0.0.1:9000"), env)
    assert got.connect == ("tcp/127.0.0.1:9000",)
    assert ZenohOptions.from_args(_args(), {}).connect == ("tcp/127.0.0.1:7447",)
    router = ZenohOptions.from_args(_args("--listen", "tcp/127.0.0.1:7000"), {}, mode="router")
    assert (
        router.mode == "router"
        and router.connect == ()
        and router.listen == ("tcp/127.0.0.1:7000",)
    )
    with pytest.raises(ValueError, match="must look like tcp/"):
        ZenohOptions(connect=("localhost",))
    with pytest.raises(ValueError, match="zenoh mode"):
        ZenohOptions(mode="server")


def test_a_missing_zenoh_config_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="zenoh config file not found"):
        ZenohOptions(config_file=tmp_path / "z.json5").to_config()
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ValueError, match="bad.json5: not a valid zenoh config"):
        ZenohOptions(config_file=bad).to_config()


def test_key_space() -> None:
    k = Keys("town")
    assert k.detections("cam1") == "vtwin/town/cam/cam1/detections"
    assert k.collision("Z1") == "vtwin/town/zone/Z1/collision"
    assert k.alive("detector", "cam1/42") == "vtwin/town/alive/detector/cam1/42"
    assert k.log == "vtwin/town/log/collision" and k.status == "vtwin/town/status"


def test_the_queue_drops_the_oldest_and_counts() -> None:
    q: BoundedQueue[int] = BoundedQueue(3)
    for i in range(5):
        q.put(i)
    assert q.dropped == 2 and q.put_count == 5
    assert [q.get(0), q.get(0), q.get(0), q.get(0)] == [2, 3, 4, None]


def test_sources_per_camera(tmp_path: Path) -> None:
    from vtwin.common.site import SiteConfig
    from vtwin.services.detector import camera_source
    from vtwin.services.up import resolve_sources

    site = SiteConfig.load(Path(__file__).parents[3] / "deploy" / "example-site" / "site.yaml")
    (tmp_path / "cam1.mp4").write_bytes(b"")
    with pytest.raises(ValueError, match="no video for camera"):
        resolve_sources(site, [str(tmp_path)], None)
    (tmp_path / "cam2.mp4").write_bytes(b"")
    assert [c for c, _ in resolve_sources(site, [str(tmp_path)], None)] == ["cam1", "cam2"]
    assert resolve_sources(site, ["rtsp://x/1"], 1) == [("cam1", "rtsp://x/1")]
    with pytest.raises(ValueError, match="1 source"):
        resolve_sources(site, ["a.mp4"], None)
    with pytest.raises(ValueError, match="--cameras 3"):
        resolve_sources(site, ["a", "b", "c"], 3)
    assert camera_source(site, "cam2", "rtsp://h/{camera}") == "rtsp://h/cam2"
    assert camera_source(site, "cam1", None).endswith("example-site/cam1.mp4")


def test_the_heartbeat_touches_its_file_at_most_once_a_period(tmp_path: Path) -> None:
    import os

    from vtwin.services.bus import Heartbeat

    f = tmp_path / "alive"
    hb = Heartbeat(str(f), period_s=3600.0)
    hb.beat()
    assert f.exists()
    os.utime(f, (0, 0))
    hb.beat()  # within the period: not touched again
    assert f.stat().st_mtime == 0
    Heartbeat(None).beat()  # no file configured: nothing to do
    broken = Heartbeat(str(tmp_path / "missing-dir" / "alive"))
    broken.beat()  # an unwritable file is given up on, not raised
    assert broken.path is None


def test_lease_and_credentials_come_from_the_environment(tmp_path: Path) -> None:
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    env = {
        "VTWIN_ZENOH_LEASE_MS": "2500",
        "VTWIN_ZENOH_USER": "vtwin",
        "VTWIN_ZENOH_PASSWORD_FILE": str(pw),
    }
    opts = ZenohOptions.from_args(_args(), env)
    assert opts.lease_ms == 2500 and opts.user == "vtwin" and opts.password_file == pw
    cfg = opts.to_config()
    assert cfg.get_json("transport/link/tx/lease") == "2500"
    assert cfg.get_json("transport/auth/usrpwd/password") == '"s3cret"'
    assert ZenohOptions.from_args(_args("--lease-ms", "800"), env).lease_ms == 800
    with pytest.raises(ValueError, match="lease must be an integer"):
        ZenohOptions.from_args(_args(), {"VTWIN_ZENOH_LEASE_MS": "1s"})
    with pytest.raises(ValueError, match="needs both VTWIN_ZENOH_USER and"):
        ZenohOptions.from_args(_args(), {"VTWIN_ZENOH_USER": "vtwin"})
    empty = tmp_path / "empty"
    empty.write_text("\n")
    with pytest.raises(ValueError, match="password file is empty"):
        ZenohOptions(user="vtwin", password_file=empty).to_config()
    # A config file's own endpoints stand unless --connect is given.
    cfg_file = tmp_path / "c.json5"
    cfg_file.write_text('{ connect: { endpoints: ["tls/router:7447"] } }')
    from_file = ZenohOptions.from_args(_args("--zenoh-config", str(cfg_file)), {})
    assert from_file.connect == ()
    assert "tls/router:7447" in from_file.to_config().get_json("connect/endpoints")


def test_watch_rows_show_kind_who_yields_and_the_services_alarm() -> None:
    from vtwin.common.messages import CollisionMessage
    from vtwin.services.watch import collision_row

    key = "vtwin/twin/zone/A/collision"
    new = CollisionMessage(
        1.0, (3, 7), 0.42, 4, 2, ("a", "b"), (0.0, 0.0), 1.2, "A", "crossing", 7, True
    )
    row = collision_row(new, key)
    assert "crossing (7 yields)" in row and row.endswith(f"{key} !")  # the service's alarm
    quiet = CollisionMessage(1.0, (3, 7), 0.9, 4, 2, ("a", "b"), (0.0, 0.0), 1.2, "A", alarm=False)
    assert not collision_row(quiet, key).endswith("!")
    old = CollisionMessage(1.0, (3, 7), 0.6, 4, 2, ("a", "b"), (0.0, 0.0), 1.2, "A")
    assert collision_row(old, key).endswith(f"{key} !")  # an old service: p >= 0.5


def test_watch_shows_a_pair_from_min_p_and_clears_it_once() -> None:
    from vtwin.common.messages import CollisionMessage
    from vtwin.services.watch import AlarmFilter, local_time

    def msg(p: float, alarm: bool | None = None, ids: tuple[int, int] = (3, 7)) -> CollisionMessage:
        return CollisionMessage(1.0, ids, p, 4, 2, ("a", "b"), (0.0, 0.0), 1.2, "A", alarm=alarm)

    f = AlarmFilter(0.5)
    states = [f.state(msg(p, a)) for p, a in
              [(0.1, False), (0.3, True), (0.6, True), (0.55, False), (0.2, False), (0.0, False),
               (0.7, None)]]  # fmt: skip
    assert states == [None, "alarm", "alarm", "risk", "clear", None, "alarm"]
    assert f.state(msg(0.9, ids=(1, 2))) == "alarm" and f.state(msg(0.0, ids=(1, 2))) == "clear"
    assert len(local_time(1_765_000_000.257)) == 11 and local_time(1_765_000_000.257)[-3:] == ".25"


def test_the_status_line_names_cameras_whose_clock_is_off() -> None:
    import time

    from vtwin.common.messages import StatusMessage, encode
    from vtwin.services.watch import StatusBoard

    board = StatusBoard("twin", "tcp/127.0.0.1:1")  # never entered: no session
    st = StatusMessage(
        time.time(), "tracker", "i", {"cam1": "up", "cam2": "up", "cam3": "clock"},
        {"ticks": 9}, {}, {"cam1": 0.004, "cam2": -0.5, "cam3": 3.0},
    )  # fmt: skip
    board.on_status(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: encode(st))))
    line = board.line()
    assert "cams up cam1,cam2 down -" in line and "clock too far off cam3" in line
    assert "clocks cam2 -0.50s, cam3 +3.00s" in line  # cam1's 4 ms is not worth a word


def test_the_status_line_says_when_the_loggers_disk_cannot_be_written() -> None:
    import time

    from vtwin.common.messages import StatusMessage, encode
    from vtwin.services.watch import StatusBoard

    board = StatusBoard("twin", "tcp/127.0.0.1:1")
    st = StatusMessage(
        time.time(), "logger", "i", {}, {"stored": 40, "held": 12, "lost": 0},
        {"disk": "database or disk is full"},
    )  # fmt: skip
    board.on_status(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: encode(st))))
    assert board.line() == "logger: 40 stored DISK: database or disk is full, 12 held"
