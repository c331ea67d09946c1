from __future__ import annotations

import hashlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import DOCKER_TESTS, shared_build

pytest.importorskip("libsumo", reason="the twin needs the 'twin' extra (eclipse-sumo, libsumo)")


_docker_checked = False


def pytest_runtest_setup(item: pytest.Item) -> None:
    """On the process that runs the live tests (all of them without ``-n``), the first one
    starts the Docker test's stand-in base image in the background, niced, when that test is
    in the run and could find an engine (tests/docker_engine.py)."""
    global _docker_checked
    if _docker_checked or "realtime" not in item.keywords:
        return
    _docker_checked = True
    from tests.docker_engine import start_base_rootfs

    docker_here = bool(shutil.which("docker") or shutil.which("dockerd"))
    if not docker_here and os.environ.get("VTWIN_TEST_DOCKER") != "install":
        return
    if any(
        it.module is not None and it.module.__name__ == DOCKER_TESTS for it in item.session.items
    ):
        start_base_rootfs()


def pytest_sessionfinish(session: pytest.Session) -> None:
    from tests.docker_engine import stop_base_rootfs

    stop_base_rootfs()


@pytest.fixture(scope="session")
def small_suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One collision and one safe scenario of our town, with small videos: built once."""
    from tests.helpers import SMALL_SUITE
    from vtwin.twin.suite import SuiteOptions, generate_suite

    return shared_build(
        tmp_path_factory, "suite", lambda out: generate_suite(SuiteOptions(out=out, **SMALL_SUITE))
    )


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture(scope="session")
def bus_suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo's suite (our town, seed 7: a collision and a near miss, 12 s, 20 fps, four
    1280x720 cameras, built by the demo's own code) and its path maps: the pipeline's tests run
    the detector on its videos, and the demo's test runs the demo on a copy of it."""
    from vtwin.harness.demo import demo_suite
    from vtwin.twin.pathbuild import PathBuildOptions, build_paths

    def build(out: Path) -> None:
        demo_suite(out)
        build_paths(
            PathBuildOptions(site=out / "site.yaml", out=out / "paths.json", progress=False)
        )

    # VTWIN_TEST_BUS_SUITE: a folder to build it in once and reuse (when iterating locally).
    cached = os.environ.get("VTWIN_TEST_BUS_SUITE")
    if cached:
        if not (Path(cached) / "paths.json").is_file():
            build(Path(cached))
        return Path(cached)
    return shared_build(tmp_path_factory, "bus-suite", build)


@contextmanager
def router_and_tracker(
    site: Path, log: Path, *tracker_args: str
) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """A router on a free loopback port and a tracker of ``site`` on it (its log to ``log``,
    ``tracker_args`` added to its command): yields the endpoint and the tracker's process;
    stops both by PID."""
    from vtwin.services.router import wait_for_endpoint

    repo = Path(__file__).resolve().parents[2]
    endpoint = free_endpoint()
    cli = [sys.executable, "-m", "vtwin.cli"]
    router = subprocess.Popen([*cli, "router", "--listen", endpoint], cwd=repo)
    tracker = None
    try:
        assert wait_for_endpoint(endpoint, 15)
        with open(log, "wb") as log_file:
            tracker = subprocess.Popen(
                [*cli, "tracker", "--site", str(site), "--connect", endpoint, *tracker_args],
                cwd=repo,
                stderr=log_file,
            )
        yield endpoint, tracker
    finally:
        for p in (tracker, router):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=10)


_detections: dict[bytes, Any] = {}


def _detector() -> Any:
    """The committed model, its output kept per frame (by the frame's bytes) for this test
    process: tests that replay the same videos in process run the network once."""
    from vtwin.common.detection import Detector
    from vtwin.models import default_model

    net = Detector(default_model())

    def detect(img: Any) -> Any:
        key = hashlib.blake2b(memoryview(img), digest_size=16).digest()
        if key not in _detections:
            _detections[key] = net(img)
        return _detections[key]

    return detect


def in_process_collisions(
    suite: Path,
    info: dict[str, Any],
    start: float,
    turns: dict[str, float] | None = None,
    seen: dict[str, float] | None = None,
) -> list[Any]:
    """The collision messages of one scenario's videos through every stage in one process
    (the committed model), frame 0 captured at ``start``; ``turns`` is filled with the turn
    counts the tracker stage saw, after ``seen`` (counts a previous run kept) joined them."""
    from vtwin.common.paths import PathMap
    from vtwin.common.pipeline import FusionStage
    from vtwin.common.site import SiteConfig
    from vtwin.harness.replay import replay_videos

    site = SiteConfig.load(suite / "site.yaml")
    path_map = PathMap.load(suite / "paths.json")
    fusion = FusionStage(site, path_map)
    if seen:
        fusion.pipeline.predictor.add_seen(seen)
    out = []
    for fr in replay_videos(
        site, path_map, suite / info["id"], _detector(), info["fps"], start=start, fusion=fusion
    ):
        out.extend(fr.collisions)
    if turns is not None:
        turns.update(fusion.pipeline.predictor.seen_counts())
    return out


def detector_log_counts(log_dir: Path) -> tuple[int, int]:
    """Frames the detectors published and dropped, summed over cameras, from the last line
    each writes to its log (``N frames read, P published, D dropped``)."""
    published = dropped = 0
    for log in log_dir.glob("detector-*.log"):
        for m in re.finditer(r"frames read, (\d+) published, (\d+) dropped", log.read_text()):
            published += int(m.group(1))
            dropped += int(m.group(2))
    return published, dropped
