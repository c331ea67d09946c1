from __future__ import annotations

import socket
from pathlib import Path

import pytest

pytest.importorskip("libsumo", reason="the twin needs the 'twin' extra (eclipse-sumo, libsumo)")


@pytest.fixture(scope="session")
def small_suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One collision and one safe scenario of our town, with small videos: built once."""
    from tests.helpers import SMALL_SUITE
    from twin.suite import SuiteOptions, generate_suite

    out = tmp_path_factory.mktemp("suite")
    generate_suite(SuiteOptions(out=out, **SMALL_SUITE))
    return out


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture(scope="session")
def bus_suite(small_suite: Path) -> Path:
    """The small twin suite with its path maps."""
    from twin.pathbuild import PathBuildOptions, build_paths

    if not (small_suite / "paths.json").is_file():
        build_paths(
            PathBuildOptions(
                site=small_suite / "site.yaml", out=small_suite / "paths.json", progress=False
            )
        )
    return small_suite
