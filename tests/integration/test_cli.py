"""The `vtwin` command as a user runs it: a real process, real files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import pytest

from tests.helpers import vtwin

pytestmark = pytest.mark.integration


def test_help_lists_the_subcommands() -> None:
    res = vtwin("--help")
    assert res.returncode == 0
    for sub in ("demo", "bench"):
        assert sub in res.stdout


def test_unknown_subcommand_fails_with_usage() -> None:
    res = vtwin("nope")
    assert res.returncode == 2
    assert "invalid choice" in res.stderr


@pytest.mark.slow
@pytest.mark.realtime
def test_demo_runs_the_twin_and_writes_videos_pictures_and_summary(
    bus_suite: Path, tmp_path: Path
) -> None:
    """The demo runs the distributed pipeline (router, detectors, tracker, collision, logger as
    processes) on the twin's videos; its figures are those of the same code in one process
    (vtwin eval --from video) when no frame was dropped, late or moved by a clock correction.
    Run as a second demo into
    one folder is: on the suite its own code built before (``bus_suite``, copied), reused."""
    pytest.importorskip("libsumo")
    from tests.integration.conftest import free_endpoint

    shutil.copytree(bus_suite, tmp_path / "suite")
    built = {str(p): p.stat().st_mtime_ns for p in (tmp_path / "suite").rglob("*.mp4")}
    res = vtwin("demo", "--out", str(tmp_path), "--quiet", "--listen", free_endpoint())
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    by_label = {s["label"]: s for s in summary["scenarios"]}
    assert set(by_label) == {"collision", "safe"}
    (crash,) = by_label["collision"]["collisions"]
    assert crash["ids"] == ["s0", "s1"]
    assert isinstance(crash["warned_before"], bool)
    assert by_label["safe"]["collisions"] == []
    for sc in summary["scenarios"]:
        img = cv2.imread(sc["picture"])
        assert img is not None and img.shape[0] > 300
        cap = cv2.VideoCapture(sc["video"])
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 240
        cap.release()
        # A tick is missing only where every camera dropped that frame.
        assert sc["ticks"] >= sc["frames"] - 2 - sc["dropped_frames"], sc
        assert sc["stored_in_logger"] == sc["collision_messages"]
    assert str(tmp_path) in res.stdout
    assert built == {str(p): p.stat().st_mtime_ns for p in (tmp_path / "suite").rglob("*.mp4")}
    ev = vtwin("eval", str(tmp_path / "suite"), "--from", "video", "--json", "--workers", "2")
    assert ev.returncode == 0, ev.stderr
    scored = {s["id"]: s for s in json.loads(ev.stdout)["per_scenario"]}
    for sc in summary["scenarios"]:
        # Every frame a detector dropped or the tracker got late is one no tick held.
        assert sc["frames_not_in_ticks"] >= sc["dropped_frames"] + sc["late_frames"], sc
        # A busy machine lost frames or ticks, or its transit delays were taken for a camera
        # clock off ours (frames moved in time): the runs saw different inputs.
        lost = sc["frames_not_in_ticks"] or sc["ticks"] != sc["frames"]
        if lost or sc["clock_corrected_frames"]:
            continue
        mine, theirs = sc["collisions"], scored[sc["id"]]["collisions"]
        assert [c["warned_before"] for c in mine] == [c["warned_before"] for c in theirs], sc
        assert scored[sc["id"]]["idf1"] == pytest.approx(sc["idf1"], abs=1e-6), sc


@pytest.mark.slow
def test_bench_core_prints_the_documented_json() -> None:
    res = vtwin("bench", "core", "--json", "--quick")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert set(out["tick_ms"]) == {"10", "50", "200"}
    assert all(v > 0 for v in out["tick_ms"].values())
    assert out["kdtree_speedup"] > 0 and out["reference_speedup_50"] > 0


@pytest.mark.parametrize(
    ("files", "args", "message"),
    [
        ({}, ["eval", "{dir}"], "not a twin suite (no site.yaml); a suite made by"),
        ({"site.yaml": "site: x\n"}, ["eval", "{dir}"], "not a twin suite (no manifest.json"),
        ({}, ["eval", "{dir}/nope"], "nope: no such folder"),
        ({}, ["demo", "--model", "{dir}/missing.onnx"], "missing.onnx: model file not found"),
        ({"site.yaml": "site: x\ncameras: {}\n"}, ["eval", "{dir}"], "cameras: must be a list"),
        (
            {"site.yaml": "site: x\nthresholds: {dtt: 1}\n"},
            ["eval", "{dir}"],
            "thresholds.dtt: unknown key",
        ),
        (
            {"net.xml": "<nope/>"},
            ["twin", "suite", "--out", "{dir}/out", "--net", "{dir}/net.xml", "--no-video"],
            "not a SUMO network",
        ),
    ],
)
def test_bad_input_is_one_clear_line_and_a_nonzero_exit(
    tmp_path: Path, files: dict, args: list, message: str
) -> None:
    """Regression: a malformed file ended in a Python traceback instead of a message."""
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    res = vtwin(*[a.format(dir=tmp_path) for a in args])
    assert res.returncode == 1
    assert message in res.stderr
    assert "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
