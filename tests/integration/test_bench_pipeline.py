"""``vtwin bench pipeline`` on the cameras' sub-streams with the four cameras shared by two
detector processes: the whole pipeline really run, every frame of the replay accounted for,
and the documented JSON."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.helpers import vtwin
from tests.integration.conftest import free_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.realtime]


def test_bench_pipeline_replays_the_sub_streams_through_two_detector_processes() -> None:
    res = vtwin(
        "bench", "pipeline", "--json", "--no-loaded", "--stream", "sub", "--detectors", "2",
        "--model", "vtwin-int8", "--listen", free_endpoint(), timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    # The model by its file, as `vtwin bench detector` names it.
    assert (out["stream"], out["detector_processes"], out["model"]) == (
        "sub",
        2,
        "vtwin-detector-int8.onnx",
    )
    assert "loaded" not in out and "streams" not in out
    # The machine's speed, timed on the idle machine before the runs and after them.
    assert all(0 < out["reference_ms_per_frame"][k] < 1000 for k in ("before", "after"))
    # Two detector processes of two cameras each, named by their cameras.
    assert sorted(n for n in out["cpu_s"] if n.startswith("detector")) == [
        "detector-cam1+cam2",
        "detector-cam3+cam4",
    ]
    # Every frame of the 4 x 12 s x 20 fps replay read, published or counted as dropped.
    assert out["expected_frames"] == 960
    assert out["frames"] == 960
    assert 0 < out["ticks"] <= 240 and out["collision_messages"] > 0
    assert 0 < out["cpu_share"] <= 1
    for role in ("detector", "tracker", "collision", "logger", "router"):
        assert out["cpu_cores_by_service"][role] > 0
        assert out["memory_mib_by_service"][role]["rss"] > 0
    assert out["keeps_up"] == (
        out["dropped_frames"] + out["late_frames"] == 0
        and out["latency_ms_p99"] <= out["targets"]["latency_ms_p99"]
    )


def test_bench_pipeline_names_a_bad_stream_process_count_rate_or_model(tmp_path: Path) -> None:
    res = vtwin("bench", "pipeline", "--stream", "hd")
    assert res.returncode != 0 and "must be main, sub or main,sub" in res.stderr
    res = vtwin("bench", "pipeline", "--detectors", "5")
    assert res.returncode == 1 and "--detectors must be 1 to 4 processes, got 5" in res.stderr
    res = vtwin("bench", "pipeline", "--fps", "0")
    assert res.returncode == 1 and "--fps must be 1 to 120 frames a second, got 0" in res.stderr
    assert "Traceback" not in res.stderr
    # A model is checked before anything starts: a missing file, then one that is not ONNX.
    res = vtwin("bench", "pipeline", "--model", str(tmp_path / "gone.onnx"))
    assert res.returncode == 1 and "gone.onnx: model file not found" in res.stderr
    (tmp_path / "text.onnx").write_text("not a model")
    res = vtwin("bench", "pipeline", "--model", str(tmp_path / "text.onnx"))
    assert res.returncode == 1 and "text.onnx: not a usable ONNX model" in res.stderr
    assert "Traceback" not in res.stderr
