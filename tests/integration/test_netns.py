"""A camera on another host: its detector runs in its own network namespace, joined to this
one by a veth pair, and reaches the router over TCP. The link is cut and restored; the
pipeline stops waiting for the camera and takes it back.

Needs root and ``ip netns`` (iproute2); skipped with the reason otherwise. The router listens on
the veth's host address too: that link exists only between this test's two namespaces."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.integration.conftest import free_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.faults, pytest.mark.realtime]


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def namespace() -> Iterator[tuple[str, str, str]]:
    """``(netns, host veth, host address)``; removed afterwards."""
    from vtwin.benchmarks.netns import NamespaceUnavailable, veth_namespace

    try:
        with veth_namespace("vtwin", 231) as (ns, host_if, host_ip, _):
            yield ns, host_if, host_ip
    except NamespaceUnavailable as e:
        pytest.skip(str(e))


def test_a_detector_in_another_network_namespace_survives_a_cut_link(
    bus_suite: Path, tmp_path: Path, namespace: tuple[str, str, str]
) -> None:
    from tests.integration.test_faults import _cam_state, _until
    from vtwin.services.router import wait_for_endpoint
    from vtwin.services.up import ProcessGroup, UpOptions, child_env, start_detectors
    from vtwin.services.watch import Recorder

    ns, host_if, host_ip = namespace
    endpoint = free_endpoint()
    remote = f"tcp/{host_ip}:{free_endpoint().rsplit(':', 1)[1]}"
    site = str(bus_suite / "site.yaml")
    manifest = json.loads((bus_suite / "manifest.json").read_text())
    sid = next(s["id"] for s in manifest["scenarios"] if s["label"] == "collision")
    opts = UpOptions(site=Path(site), listen=endpoint, db=tmp_path / "log.sqlite", replay_speed=0.5)
    group = ProcessGroup(child_env(endpoint), tmp_path / "logs")
    remote_det: subprocess.Popen[bytes] | None = None
    try:
        group.start("router", ["router", "--listen", f"{endpoint},{remote}"])
        assert wait_for_endpoint(endpoint, 15)
        group.start("logger", ["logger", "--db", str(opts.db), "--site", site])
        group.start("collision", ["collision", "--site", site])
        group.start("tracker", ["tracker", "--site", site])
        with Recorder("twin", endpoint) as rec:
            rec.wait_for_services(("tracker", "collision", "logger"))
            start_at = time.time() + 4.0
            pairs = [(f"cam{k}", str(bus_suite / sid / f"cam{k}.mp4")) for k in (1, 2, 3)]
            start_detectors(group, opts, pairs, start_at)
            with open(tmp_path / "logs" / "detector-cam4-netns.log", "wb") as log:
                remote_det = subprocess.Popen(
                    ["ip", "netns", "exec", ns, sys.executable, "-m", "vtwin.cli", "detector",
                     "--site", site, "--camera", "cam4", "--source",
                     str(bus_suite / sid / "cam4.mp4"), "--start-at", f"{start_at:.3f}",
                     "--replay-speed", "0.5", "--connect", remote],
                    env=child_env(remote), stdout=log, stderr=subprocess.STDOUT,
                )  # fmt: skip
            _until("cam4 (other namespace) up", lambda: _cam_state(rec, "cam4", 0) == "up", 20)
            t_cut = time.time()
            _ip("link", "set", host_if, "down")
            down = _until(
                "cam4 down after the cut", lambda: _cam_state(rec, "cam4", t_cut) == "down", 5
            )
            n0 = len(rec.tracks)
            time.sleep(1.5)
            ticks_while_cut = len(rec.tracks) - n0
            t_restore = time.time()
            _ip("link", "set", host_if, "up")
            back = _until(
                "cam4 up after the link is restored",
                lambda: _cam_state(rec, "cam4", t_restore) == "up",
                15,
            )
    finally:
        if remote_det is not None and remote_det.poll() is None:
            remote_det.send_signal(signal.SIGTERM)
            try:
                remote_det.wait(timeout=10)
            except subprocess.TimeoutExpired:
                remote_det.kill()
                remote_det.wait()
        group.stop_all()
    assert ticks_while_cut >= 10, "the other cameras went on while the link was cut"
    print(
        f"netns camera: link cut -> cam4 down after {down:.2f} s ({ticks_while_cut} ticks from"
        f" the others in 1.5 s); link restored -> cam4 up after {back:.2f} s"
    )
