"""Bad input to the services: a clear one-line error and a non-zero exit before anything starts,
or, for malformed messages on the bus, a counted rejection while the service keeps serving."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from tests.helpers import vtwin
from tests.integration.conftest import free_endpoint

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


@pytest.mark.slow
def test_malformed_messages_are_counted_and_the_tracker_keeps_serving(
    bus_suite: Path, tmp_path: Path
) -> None:
    from common.messages import DetectionsMessage, decode_status, decode_tracks, encode
    from services.bus import ZenohOptions, open_session

    endpoint = free_endpoint()
    env_args = ["--connect", endpoint]
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--listen", endpoint], cwd=REPO
    )
    tracker = None
    try:
        from services.router import wait_for_endpoint

        assert wait_for_endpoint(endpoint, 15)
        with open(tmp_path / "tracker.log", "wb") as log_file:
            tracker = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "tracker", "--site",
                 str(bus_suite / "site.yaml"), *env_args],
                cwd=REPO, stderr=log_file,
            )  # fmt: skip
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
        log = (tmp_path / "tracker.log").read_text()
        assert "rejected a detections message: boxes[0][3]: must be finite" in log
    finally:
        for p in (tracker, router):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=10)
