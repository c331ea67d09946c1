"""The signal feed replayed beside a twin scenario's videos: one message per change, stamped
like the frames, and ``vtwin up`` starts it for a scenario folder with a truth file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vtwin.services.signals import timeline
from vtwin.services.up import signal_truth
from vtwin.twin.truth import ScenarioTruth


def _truth(signals: dict[str, list[str]], fps: float = 10.0) -> ScenarioTruth:
    n = max(len(v) for v in signals.values())
    z = np.zeros(0, dtype=np.int32)
    return ScenarioTruth(
        fps=fps,
        frame_times=np.arange(n) / fps,
        vehicles=[],
        pose_frame=z,
        pose_vehicle=z,
        pose=np.zeros((0, 4)),
        signals=signals,
    )


def test_changes_are_stamped_like_frames_with_the_time_to_the_next(tmp_path: Path) -> None:
    tr = _truth({"A": ["Gr"] * 5 + ["yr"] * 3 + ["rG"] * 2, "B": ["G"] * 10})
    assert tr.signal_changes() == [
        (0.0, "A", "Gr", 0.5),
        (0.0, "B", "G", None),
        (0.5, "A", "yr", 0.3),
        (0.8, "A", "rG", None),
    ]
    tr.save(tmp_path / "truth.msgpack")
    msgs = timeline(tmp_path / "truth.msgpack", start_at=1000.0)
    assert [(m.t, m.tls, m.state) for m in msgs] == [
        (1000.0, "A", "Gr"),
        (1000.0, "B", "G"),
        (1000.5, "A", "yr"),
        (1000.8, "A", "rG"),
    ]


def test_up_replays_signals_only_for_a_scenario_folder(tmp_path: Path) -> None:
    assert signal_truth([str(tmp_path)]) is None
    _truth({"A": ["G"]}).save(tmp_path / "truth.msgpack")
    assert signal_truth([str(tmp_path)]) == tmp_path / "truth.msgpack"
    assert signal_truth(["a.mp4", "b.mp4"]) is None
