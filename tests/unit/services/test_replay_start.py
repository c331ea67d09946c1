"""``--start-at``: an epoch, or ``clock`` (file replays in step with the wall clock)."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import pytest

from vtwin.services.detector import CLOCK, replay_start, start_time

FPS = 20.0
FRAMES = 37


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A clip whose frame k is grey level 6 k (so a read tells which frame it was)."""
    path = tmp_path_factory.mktemp("clip") / "clip.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (32, 24))
    for k in range(FRAMES):
        out.write(np.full((24, 32, 3), 6 * k, np.uint8))
    out.release()
    return path


def _frame_index(cap: cv2.VideoCapture) -> int:
    ok, frame = cap.read()
    assert ok
    return round(float(frame.mean()) / 6)


@pytest.mark.parametrize("now", [1_797_336_190.44, 1_797_336_191.01, 1_797_336_203.7])
def test_clock_replays_join_the_same_instant_whenever_they_start(clip: Path, now: float) -> None:
    cap = cv2.VideoCapture(str(clip))
    start, first = replay_start(CLOCK, FPS, cap, now)
    t_first = start + first / FPS
    assert now <= t_first < now + 1 / FPS  # the next frame due, never one in the past
    assert _frame_index(cap) == first % FRAMES
    # Any other start lands on the same schedule: frame (seq % FRAMES) at seq / FPS.
    other = cv2.VideoCapture(str(clip))
    start2, first2 = replay_start(CLOCK, FPS, other, now + 5.3)
    assert start2 == start == 0.0
    assert _frame_index(other) == first2 % FRAMES
    assert abs((first2 - first) - 5.3 * FPS) <= 1


def test_an_epoch_or_now_starts_at_frame_zero(clip: Path) -> None:
    cap = cv2.VideoCapture(str(clip))
    assert replay_start(1000.5, FPS, cap, 2000.0) == (1000.5, 0)
    assert replay_start(None, FPS, cap, 2000.0) == (2000.0, 0)
    assert _frame_index(cap) == 0


def test_clock_needs_a_clip_with_a_frame_count() -> None:
    with pytest.raises(ValueError, match="known frame count"):
        replay_start(CLOCK, FPS, None, 10.0)


def test_start_at_parses_an_epoch_or_clock() -> None:
    assert start_time("clock") == start_time(" Clock ") == CLOCK
    assert start_time("1797336190.5") == 1797336190.5
    with pytest.raises(argparse.ArgumentTypeError, match="epoch time in seconds, or 'clock'"):
        start_time("tomorrow")
