"""Bad input to the services: a clear one-line error and a non-zero exit before anything starts,
or, for malformed messages on the bus, a counted rejection while the service keeps serving."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest

from tests.helpers import vtwin
from tests.integration.conftest import free_endpoint, router_and_tracker

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
SITE = REPO / "deploy" / "example-site" / "site.yaml"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["detector", "--site", str(SITE), "--camera", "cam1", "--source", "x.mp4",
          "--model", "missing.onnx"], "missing.onnx: model file not found"),
        (["detector", "--site", str(SITE), "--camera", "cam9", "--source", "x.mp4"],
         "no camera 'cam9'; the site has cam1, cam2"),
        (["detector", "--site", str(SITE), "--camera", "cam1", "--source", "nope.mp4"],
         "source 'nope.mp4': file not found"),
        (["tracker", "--site", str(SITE)], "paths file"),
        (["collision", "--site", "nope.yaml"], "nope.yaml: cannot read site file"),
        (["router", "--zenoh-config", "nope.json5"], "nope.json5: zenoh config file not found"),
        (["detector", "--site", str(SITE), "--camera", "cam1", "--source", "x.mp4",
          "--connect", "localhost"], "must look like tcp/127.0.0.1:7447"),
        (["up", "--site", str(SITE), "--queue", "0"], "--queue must be at least 1 frame, got 0"),
        (["router", "--access-control", str(SITE)], "--access-control needs user names"),
        (["router", "--private-history"], "--private-history needs --access-control SITE"),
        (["router", "--users", "nope-users", "--listen", "tcp/127.0.0.1:1"],
         "nope-users: zenoh users file not found"),
        (["tracker", "--site", str(SITE), "--max-clock-offset-s", "0"],
         "--max-clock-offset-s must be more than 0.02 s"),
        (["tracker", "--site", str(SITE), "--tick-s", "0"], "--tick-s must be > 0 seconds, got 0"),
        (["detector", "--site", str(SITE), "--camera", "cam1", "--source", "x.mp4",
          "--clock-offset-s", "nan"], "--clock-offset-s and --clock-drift must be finite"),
        (["up", "--site", str(SITE), "--max-wait-ms", "-5"], "--max-wait-ms must be >= 0"),
        (["collision", "--site", str(SITE), "--cache", "0"],
         "--cache must be at least 1 message per zone, got 0"),
        (["up", "--site", str(SITE), "--detectors", "0"],
         "--detectors must be at least 1 process, got 0"),
        (["detector", "--site", str(SITE), "--camera", "cam1,cam9", "--source", "{camera}.mp4"],
         "no camera 'cam9'; the site has cam1, cam2"),
        (["detector", "--site", str(SITE), "--camera", "cam1,cam1", "--source", "{camera}.mp4"],
         "each camera once, and auto alone"),
        (["detector", "--site", str(SITE), "--camera", "all", "--source", "x.mp4"],
         "one --source for 2 cameras: it must hold {camera}"),
        (["detector", "--site", str(SITE), "--camera", "cam1,cam2", "--source", "a.mp4",
          "--source", "b.mp4", "--source", "c.mp4"], "3 --source for 2 camera(s) (cam1, cam2)"),
        (["detector", "--site", str(SITE), "--camera", "cam1,cam2", "--source", "x.mp4",
          "--source", "nope.mp4"], "source 'x.mp4': file not found"),
    ],
)  # fmt: skip
def test_bad_arguments_and_files_give_one_clear_line(args: list[str], message: str) -> None:
    res = vtwin(*args)
    assert res.returncode == 1, res.stderr
    assert message in res.stderr
    assert "Traceback" not in res.stderr


def test_a_model_that_is_not_onnx_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "weights.onnx"
    bad.write_bytes(b"\x00not a model")
    video = tmp_path / "cam1.mp4"
    video.write_bytes(b"")
    res = vtwin("detector", "--site", str(SITE), "--camera", "cam1", "--source", str(video),
                 "--model", str(bad))  # fmt: skip
    assert res.returncode == 1
    assert "weights.onnx: not a usable ONNX model" in res.stderr


GOOD_PATHS = {
    "format": "vtwin-paths",
    "version": 1,
    "spacing": 0.25,
    "paths": [{"id": "p1", "points": [[0.0, 0.0], [0.25, 0.0], [0.5, 0.0]]}],
}


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("site: unknown key", "site.yaml: thresholds.d_pth: unknown key (known: d_path"),
        ("site: not YAML", "site.yaml: not valid YAML at line"),
        ("site: wrong type", "site.yaml: thresholds.d"),
        ("paths: not JSON", "paths.json: not valid JSON"),
        ("paths: NaN point", "paths.json: paths[0] ('p1'): path 'p1' points must be finite"),
        ("paths: wrong format", "paths.json: 'format' must be 'vtwin-paths'"),
        ("model: not ONNX", "weights.onnx: not a usable ONNX model"),
    ],
)
def test_malformed_site_paths_or_model_name_the_file_and_key_and_start_nothing(
    tmp_path: Path, case: str, message: str
) -> None:
    """``vtwin up`` checks every file its children read before starting any: the error names
    the file and the key or problem, the exit status is 1 and no router ever listens."""
    import json

    from vtwin.services.router import wait_for_endpoint

    site = tmp_path / "site.yaml"
    text = SITE.read_text()
    paths: object = GOOD_PATHS
    if case == "site: unknown key":
        text = text.replace("  d_path:", "  d_pth:")
    elif case == "site: not YAML":
        text = text.replace("site: crossroads", "site: [crossroads")
    elif case == "site: wrong type":
        text = text.replace("  d: 1.5", "  d: wide")
    site.write_text(text)
    if case == "paths: not JSON":
        (tmp_path / "paths.json").write_text("{bad")
    else:
        if case == "paths: NaN point":
            paths = json.loads(json.dumps(GOOD_PATHS).replace("[0.25, 0.0]", "[NaN, 0.0]"))
        elif case == "paths: wrong format":
            paths = {**GOOD_PATHS, "format": "geojson"}
        (tmp_path / "paths.json").write_text(json.dumps(paths))
    args = ["up", "--site", str(site), "--cameras", "1", "--sources", str(tmp_path / "cam1.mp4")]
    (tmp_path / "cam1.mp4").write_bytes(b"")
    if case == "model: not ONNX":
        (tmp_path / "weights.onnx").write_bytes(b"\x00not a model")
        args += ["--model", str(tmp_path / "weights.onnx")]
    endpoint = free_endpoint()
    res = vtwin(*args, "--listen", endpoint)
    assert res.returncode == 1, res.stderr
    assert message in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not wait_for_endpoint(endpoint, 0.5), "a router was started"


@pytest.mark.slow
@pytest.mark.realtime
def test_malformed_messages_are_counted_and_the_tracker_keeps_serving(
    bus_suite: Path, tmp_path: Path
) -> None:
    from vtwin.common.messages import DetectionsMessage, decode_status, decode_tracks, encode
    from vtwin.services.bus import ZenohOptions, open_session

    log_file = tmp_path / "tracker.log"
    with router_and_tracker(bus_suite / "site.yaml", log_file) as (endpoint, tracker):
        statuses, tracks = [], []
        with open_session(ZenohOptions("client", (endpoint,))) as s:
            s.declare_subscriber(
                "vtwin/twin/status", lambda x: statuses.append(decode_status(x.payload.to_bytes()))
            )
            s.declare_subscriber(
                "vtwin/twin/tracks", lambda x: tracks.append(decode_tracks(x.payload.to_bytes()))
            )
            key = "vtwin/twin/cam/cam1/detections"
            deadline = time.time() + 20
            while not statuses and time.time() < deadline:
                time.sleep(0.1)
            bad = [
                b"\xff\x00 random bytes",
                msgpack.packb({"v": 2, "cam": "cam1"}),
                msgpack.packb({"v": 1, "cam": "cam1", "seq": 0, "t": 1.0, "size": [640, 360],
                               "boxes": [[1, 2, 3, float("nan"), 0.9, 0]]}),
                msgpack.packb({"v": 1, "cam": "cam1", "seq": "zero", "t": 1.0,
                               "size": [640, 360], "boxes": []}),
                encode(DetectionsMessage("cam99", 0, 1.0, (640, 360))),
                msgpack.packb({"v": 1, "cam": "cam1", "seq": 0, "t": 1.0, "size": [640, 360],
                               "boxes": [[0, 0, 1, 1, 1, 0]] * 5000}),
            ]  # fmt: skip
            for payload in bad:
                s.put(key, payload)
            now = time.time()
            for k in range(5):  # then good frames: the tracker still ticks
                s.put(key, encode(DetectionsMessage("cam1", k, now + 0.05 * k, (1280, 720))))
            deadline = time.time() + 10
            while time.time() < deadline:
                if statuses and statuses[-1].counts.get("rejected", 0) >= len(bad) and tracks:
                    break
                time.sleep(0.2)
        assert tracker.poll() is None, "the tracker died on bad input"
        last = statuses[-1].counts
        assert last["rejected"] == len(bad), last
        assert last["rejected_cam"] == 1 and last["rejected_v"] == 1
        assert tracks, "no tick after the bad messages"
    log = log_file.read_text()
    assert "rejected a detections message: boxes[0][3]: must be finite" in log


def test_up_checks_every_input_before_starting(bus_suite: Path, tmp_path: Path) -> None:
    """A missing video, an unreadable one, one recorded at another rate than the site's
    cameras, no path map: one line naming it (and, for the path map, the commands that make
    one), exit 1, nothing started."""
    site = bus_suite / "site.yaml"
    cams = [f"{bus_suite}/s000/cam{k}.mp4" for k in (1, 2, 3)]
    res = vtwin("up", "--site", str(site), "--sources", *cams, str(tmp_path / "gone.mp4"))
    assert res.returncode == 1
    assert f"camera cam4: source {tmp_path / 'gone.mp4'}: file not found" in res.stderr
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00\x00\x00\x18ftypmp42 not a video")
    res = vtwin("up", "--site", str(site), "--sources", *cams, str(junk))
    assert res.returncode == 1 and "OpenCV cannot read a frame" in res.stderr
    slow = tmp_path / "slow.mp4"  # a camera recorded at 10 fps on a 20 fps site
    writer = cv2.VideoWriter(str(slow), cv2.VideoWriter.fourcc(*"mp4v"), 10.0, (1280, 720))
    for _ in range(5):
        writer.write(np.zeros((720, 1280, 3), dtype=np.uint8))
    writer.release()
    res = vtwin("up", "--site", str(site), "--sources", *cams, str(slow))
    assert res.returncode == 1
    assert f"camera cam4: source {slow}: recorded at 10 fps, but the site's cameras run at 20" in (
        res.stderr
    )
    bare = tmp_path / "site.yaml"
    bare.write_text(site.read_text())
    res = vtwin("up", "--site", str(bare), "--sources", str(bus_suite / "s000"))
    assert res.returncode == 1
    assert "paths file" in res.stderr and "vtwin paths build --site" in res.stderr
    assert "vtwin paths learn" in res.stderr
    for r in (res,):
        assert "Traceback" not in r.stderr and "router" not in r.stdout


@pytest.mark.slow
@pytest.mark.realtime
def test_a_camera_at_another_rate_than_the_sites_is_named_by_the_tracker(
    bus_suite: Path, tmp_path: Path
) -> None:
    """A live camera whose stream runs at 10 fps on a site whose cameras run at 20 (its file's
    fps): the tracker's log names it, its rate and the fix, once, and its status says so
    (``info.frame_rates_off``); a camera at the site's rate is not named."""
    from vtwin.common.messages import DetectionsMessage, decode_status, encode
    from vtwin.services.bus import ZenohOptions, open_session

    log_file = tmp_path / "tracker.log"
    with router_and_tracker(bus_suite / "site.yaml", log_file) as (endpoint, tracker):
        statuses = []
        with open_session(ZenohOptions("client", (endpoint,))) as s:
            s.declare_subscriber(
                "vtwin/twin/status", lambda x: statuses.append(decode_status(x.payload.to_bytes()))
            )
            deadline = time.time() + 20
            while not statuses and time.time() < deadline:
                time.sleep(0.1)
            now = time.time()
            for k in range(30):  # cam1 at 10 fps, cam2 at the site's 20
                s.put(
                    "vtwin/twin/cam/cam1/detections",
                    encode(DetectionsMessage("cam1", k, now + 0.1 * k, (1280, 720))),
                )
                for j in (2 * k, 2 * k + 1):
                    s.put(
                        "vtwin/twin/cam/cam2/detections",
                        encode(DetectionsMessage("cam2", j, now + 0.05 * j, (1280, 720))),
                    )
            deadline = time.time() + 10
            while time.time() < deadline:
                told = [st for st in statuses if "frame_rates_off" in st.info]
                if told:
                    break
                time.sleep(0.2)
        assert tracker.poll() is None
    assert told and told[-1].info["frame_rates_off"] == "cam1 10.0"
    log = log_file.read_text()
    named = "camera cam1 sends 10.0 frames a second, but the site's cameras run at 20"
    assert log.count(named) == 1
    assert "camera cam2 sends" not in log
