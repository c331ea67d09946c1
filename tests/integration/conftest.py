from __future__ import annotations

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
