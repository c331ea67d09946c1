"""A live camera over RTSP, from a real server (rtsp-rs, H.264 from PyAV's libx264): the
detector reads it, says the camera is down when the server goes away, reconnects with backoff
when it comes back, and stamps frames with the wall clock when they arrive."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from tests.helpers import REPO
from tests.integration.conftest import free_endpoint
from vtwin.common.messages import decode_detections, decode_status
from vtwin.services.bus import Keys, ZenohOptions, open_session
from vtwin.services.router import wait_for_endpoint

pytest.importorskip("rtsp", reason="the RTSP test server needs the test extra (rtsp-rs)")
pytest.importorskip("av", reason="the RTSP test server needs the test extra (av)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _video(file: Path, n: int = 40) -> Path:
    out = cv2.VideoWriter(str(file), cv2.VideoWriter.fourcc(*"mp4v"), 20.0, (320, 240))
    for k in range(n):
        img = np.full((240, 320, 3), 90, np.uint8)
        cv2.rectangle(img, (10 + 5 * k, 100), (60 + 5 * k, 140), (30, 30, 200), -1)
        out.write(img)
    out.release()
    return file


def _serve(video: Path, port: int) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.rtsp_server", str(video), str(port)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "serving"
    return proc


def _end(proc: subprocess.Popen[str], kill: bool = False) -> None:
    if proc.poll() is None:
        proc.kill() if kill else proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()


def _until(what: str, cond, timeout: float) -> float:  # type: ignore[no-untyped-def]
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return time.time() - t0
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.mark.realtime
def test_a_stream_that_never_opens_waits_until_stopped() -> None:
    """No server at all: the live source keeps trying (it is accepted as given) and gives up
    at once when stopped."""
    from vtwin.services.detector import LiveSource

    stop = threading.Event()
    src = LiveSource(f"rtsp://127.0.0.1:{_free_port()}/none", stop, timeout_ms=500)
    threading.Timer(1.0, stop.set).start()
    t0 = time.time()
    assert src.read() is None
    assert src.state == "down" and src.reconnects == 0
    assert time.time() - t0 < 5.0


@pytest.mark.slow
@pytest.mark.realtime
def test_detector_reads_rtsp_and_comes_back_after_the_server_restarts(tmp_path: Path) -> None:
    video = _video(tmp_path / "clip.mp4")
    port = _free_port()
    url = f"rtsp://127.0.0.1:{port}/stream"
    site = tmp_path / "site.yaml"
    h = [[0.05, 0.0, 0.0], [0.0, -0.05, 12.0], [0.0, 0.0, 1.0]]
    site.write_text(
        yaml.safe_dump(
            {
                "site": "live",
                "cameras": [
                    {"id": "pole", "source": url, "image_size": [320, 240], "homography": h}
                ],
            }
        )
    )
    endpoint = free_endpoint()
    procs: list[subprocess.Popen[str]] = []
    arrivals: list[tuple[float, float, int]] = []  # arrival, capture time, seq
    states: list[tuple[float, str, int]] = []  # arrival, camera state, reconnects
    lock = threading.Lock()

    def on_det(sample) -> None:  # type: ignore[no-untyped-def]
        m = decode_detections(bytes(sample.payload))
        with lock:
            arrivals.append((time.time(), m.t, m.seq))

    def on_status(sample) -> None:  # type: ignore[no-untyped-def]
        m = decode_status(bytes(sample.payload))
        with lock:
            states.append((time.time(), m.cams.get("pole", ""), int(m.counts["reconnects"])))

    try:
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "vtwin.cli", "router", "--listen", endpoint],
                cwd=REPO,
                text=True,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        assert wait_for_endpoint(endpoint, 15)
        server = _serve(video, port)
        procs.append(server)
        detector = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "vtwin.cli",
                "detector",
                "--site",
                str(site),
                "--camera",
                "pole",
                "--connect",
                endpoint,
            ],
            cwd=REPO,
            text=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        procs.append(detector)
        keys = Keys("live")
        with open_session(ZenohOptions("client", (endpoint,))) as session:
            session.declare_subscriber(keys.detections("pole"), on_det)
            session.declare_subscriber(keys.status_of("detector", "pole"), on_status)
            _until("20 frames from the stream", lambda: len(arrivals) >= 20, 60)
            _until("status up", lambda: any(s == "up" for _, s, _ in states), 10)
            t_kill = time.time()
            _end(server, kill=True)
            down = _until(
                "status down", lambda: any(t > t_kill and s == "down" for t, s, _ in states), 15
            )
            n_down = len(arrivals)
            time.sleep(1.5)  # the server stays away a while
            assert len(arrivals) - n_down <= 2  # no frames while it is away
            t_back = time.time()
            server = _serve(video, port)
            procs.append(server)
            back = _until("frames again", lambda: any(a > t_back for a, _, _ in arrivals), 30)
            _until(
                "status up, one reconnect",
                lambda: any(t > t_back and s == "up" and r >= 1 for t, s, r in states),
                10,
            )
            time.sleep(0.5)
        assert detector.poll() is None, "the detector exited instead of reconnecting"
        detector.terminate()
        _, err = detector.communicate(timeout=10)
        assert detector.returncode == 0, err
        assert "stream" in err and "lost" in err and "back after" in err
    finally:
        for p in procs:
            _end(p)
    with lock:
        rows = list(arrivals)
    seqs = [s for _, _, s in rows]
    stamps = [t for _, t, _ in rows]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # frame numbers go on
    assert all(
        b > a for a, b in zip(stamps, stamps[1:], strict=False)
    )  # capture times never go back
    # Stamped when grabbed: each arrives within half a second of its capture time.
    lags = [a - t for a, t, _ in rows]
    assert max(lags) < 0.5 and min(lags) > -0.05, (min(lags), max(lags))
    print(
        f"RTSP: down reported {down:.2f} s after the server died; frames again {back:.2f} s "
        f"after it restarted; capture-to-arrival lag p50 {np.median(lags) * 1e3:.0f} ms"
    )
