"""Refactors keep behaviour: the demo's scenarios give the collision messages and evaluation
figures pinned in ``tests/data/pinned-demo.json`` (see :mod:`tests.pinned`)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from tests.pinned import PINNED, pinned_behaviour

pytestmark = [pytest.mark.integration, pytest.mark.slow]
REL_TOL = 1e-3


def test_demo_collision_messages_and_figures_are_unchanged(bus_suite: Path) -> None:
    """The in-process chain on the demo's two scenarios (truth boxes, seeded noise) publishes
    the same collision messages, field for field, and ``vtwin eval`` gives the same figures for
    ours, TTC and norfair, as when the file was written; a deliberate change of the method
    rewrites the file (``python -m tests.pinned SUITE_DIR``) in its own commit. Numbers match to
    a relative 1e-3: a newer numpy or scipy moves the last digits of the probabilities (seen:
    4e-4 at most, every message, pair and figure otherwise the same)."""
    pytest.importorskip(
        "norfair", reason="the peer trackers: pip install -r requirements-peers.txt"
    )
    pinned = json.loads(PINNED.read_text())
    now = pinned_behaviour(bus_suite)
    for sid, msgs in pinned["messages"].items():
        assert len(now["messages"][sid]) == len(msgs), f"{sid}: collision messages changed"
        assert not _changed(msgs, now["messages"][sid], f"messages.{sid}")
    assert now["messages"].keys() == pinned["messages"].keys()
    assert not _changed(pinned["eval"], now["eval"])


def _changed(pinned: Any, now: Any, where: str = "eval") -> list[str]:
    """Where ``now`` differs from ``pinned``; fields added since are not differences."""
    if isinstance(pinned, dict) and isinstance(now, dict):
        return [
            d
            for k, v in pinned.items()
            for d in (_changed(v, now[k], f"{where}.{k}") if k in now else [f"{where}.{k} gone"])
        ]
    if isinstance(pinned, list) and isinstance(now, list) and len(pinned) == len(now):
        pairs = enumerate(zip(pinned, now, strict=True))
        return [d for i, (a, b) in pairs for d in _changed(a, b, f"{where}[{i}]")]
    if isinstance(pinned, float) and isinstance(now, float):
        both_nan = math.isnan(pinned) and math.isnan(now)  # a figure with nothing to measure
        same = both_nan or math.isclose(pinned, now, rel_tol=REL_TOL, abs_tol=1e-12)
        return [] if same else [f"{where}: {pinned!r} -> {now!r}"]
    return [] if pinned == now else [f"{where}: {pinned!r} -> {now!r}"]
