"""Builders shared by the tests."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from vtwin.common.geometry import resample_polyline
from vtwin.common.paths import RoutePath
from vtwin.common.prediction import Predictions


def straight_path(
    path_id: str, start: ArrayLike, end: ArrayLike, spacing: float = 0.25
) -> RoutePath:
    """A straight route from ``start`` to ``end``."""
    return RoutePath(path_id, resample_polyline(np.array([start, end], dtype=float), spacing))


def predictions(futures: Mapping[int, Mapping[str, ArrayLike]], times: ArrayLike) -> Predictions:
    """Predictions from ``{track id: {path id: (N, 2) future}}``."""
    t = np.asarray(times, dtype=float)
    path_ids = sorted({p for hyp in futures.values() for p in hyp})
    owner, path, fut = [], [], []
    for vid in sorted(futures):
        for p, f in futures[vid].items():
            owner.append(vid)
            path.append(path_ids.index(p))
            fut.append(np.asarray(f, dtype=float).reshape(len(t), 2))
    h = len(owner)
    return Predictions(
        owner=np.asarray(owner, dtype=np.int64),
        path=np.asarray(path, dtype=np.int64),
        index=np.zeros(h, dtype=np.int64),
        s=np.zeros(h),
        speed=np.zeros(h),
        future=np.asarray(fut).reshape(h, len(t), 2),
        times=t,
        path_ids=tuple(path_ids),
    )


def line(start: ArrayLike, velocity: ArrayLike, times: ArrayLike) -> np.ndarray:
    """Positions ``start + velocity * t`` at ``times``: ``(N, 2)``."""
    return (
        np.asarray(start, float)[None, :]
        + np.asarray(times, float)[:, None] * np.asarray(velocity, float)[None, :]
    )


# The options of the session's small twin suite (tests/integration/conftest.py); a test that
# regenerates it to compare bytes uses the same ones.
SMALL_SUITE = {
    # The original conflict kind and SUMO's own drivers: the harness tests were written on it.
    "mix": (("scripted", 1.0),),
    "drivers": "perfect",
    "scenarios": 2,
    "seed": 5,
    "duration": 8.0,
    "fps": 10.0,
    "width": 640,
    "height": 360,
    "progress": False,
}


def netgenerate(kind: str, out: Path) -> Path:
    """A SUMO network made by netgenerate ("grid" or "spider"), written to ``out``."""
    from vtwin.twin.network import generate_network

    return generate_network(kind, out)


REPO = Path(__file__).resolve().parents[1]


def vtwin(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run ``vtwin ARGS`` as a user does (a real process), capturing its output."""
    return subprocess.run(
        [sys.executable, "-m", "vtwin.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        cwd=REPO,
    )
