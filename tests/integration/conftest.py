from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

pytest.importorskip("libsumo", reason="the twin needs the 'twin' extra (eclipse-sumo, libsumo)")


@pytest.fixture(scope="session")
def small_suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One collision and one safe scenario of our town, with small videos: built once."""
    from tests.helpers import SMALL_SUITE
    from vtwin.twin.suite import SuiteOptions, generate_suite

    out = tmp_path_factory.mktemp("suite")
    generate_suite(SuiteOptions(out=out, **SMALL_SUITE))
    return out


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture(scope="session")
def bus_suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo's suite (our town, seed 7: a collision and a near miss, 12 s, 20 fps, four
    1280x720 cameras) and its path maps: the pipeline's tests run the detector on its videos."""
    from vtwin.harness.demo import DEMO_MIX
    from vtwin.twin.pathbuild import PathBuildOptions, build_paths
    from vtwin.twin.suite import SuiteOptions, generate_suite

    # VTWIN_TEST_BUS_SUITE: reuse a folder built by an earlier run (when iterating locally).
    cached = os.environ.get("VTWIN_TEST_BUS_SUITE")
    if cached and (Path(cached) / "paths.json").is_file():
        return Path(cached)
    out = Path(cached) if cached else tmp_path_factory.mktemp("bus-suite")
    generate_suite(
        SuiteOptions(
            out=out,
            scenarios=2,
            seed=7,
            duration=12.0,
            fps=20.0,
            collision_share=0.5,
            progress=False,
            mix=DEMO_MIX,
            drivers="perfect",
        )
    )
    build_paths(PathBuildOptions(site=out / "site.yaml", out=out / "paths.json", progress=False))
    return out
