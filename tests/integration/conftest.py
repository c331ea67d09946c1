from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("libsumo", reason="the twin needs the 'twin' extra (eclipse-sumo, libsumo)")


@pytest.fixture(scope="session")
def small_suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One collision and one safe scenario of our town, with small videos: built once."""
    from twin.suite import SuiteOptions, generate_suite

    out = tmp_path_factory.mktemp("suite")
    generate_suite(
        SuiteOptions(
            out=out,
            scenarios=2,
            seed=5,
            duration=8.0,
            fps=10.0,
            width=640,
            height=360,
            progress=False,
        )
    )
    return out
