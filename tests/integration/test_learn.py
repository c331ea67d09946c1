"""``vtwin paths learn``: from ``vtwin track``'s CSV files, and on a twin suite of ordinary
traffic against the truth-built map."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import vtwin
from vtwin.common.paths import PathMap


def _write_tracks(file: Path, lines: list[np.ndarray], per_line: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    with file.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "t", "track", "x", "y", "speed", "heading", "cams"])
        tid = 0
        for line in lines:
            for _ in range(per_line):
                tid += 1
                n = int(rng.integers(60, 80))
                xs = np.linspace(line[0], line[1], n) + rng.normal(0, 0.3, (n, 2))
                for f, (x, y) in enumerate(xs):
                    w.writerow([f, f / 20, tid, f"{x:.3f}", f"{y:.3f}", 10, 0, "c1"])


def test_learns_from_track_files_of_several_recordings(tmp_path: Path) -> None:
    east = np.array([[-50.0, -1.75], [50.0, -1.75]])
    west = np.array([[50.0, 1.75], [-50.0, 1.75]])
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    _write_tracks(a, [east, west], 2, 0)
    _write_tracks(b, [east, west], 2, 1)  # the same track ids: kept apart per file
    out = tmp_path / "paths.json"
    res = vtwin(
        "paths",
        "learn",
        "--tracks",
        str(a),
        "--tracks",
        str(b),
        "--out",
        str(out),
        "--picture",
        str(tmp_path / "learned.png"),
        "--json",
    )
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["tracks"] == 8 and summary["paths"] == 2
    assert sorted(summary["per_path"].values()) == [4, 4]
    pmap = PathMap.load(out)
    assert {round(float(np.median(p.points[:, 1])), 1) for p in pmap.paths} == {-1.8, 1.8}
    assert (tmp_path / "learned.png").stat().st_size > 1000


@pytest.mark.parametrize(
    "text, problem",
    [
        ("frame,track,x\n1,2,3\n", "not a tracks CSV"),
        ("frame,t,track,x,y\n1,0,1,2,abc\n", "not a number"),
        ("frame,t,track,x,y\n1,0,1,2,3\n2,0,1,2,4\n", "no track is long enough"),
    ],
)
def test_bad_track_files_give_one_line_and_exit_1(tmp_path: Path, text: str, problem: str) -> None:
    f = tmp_path / "tracks.csv"
    f.write_text(text)
    res = vtwin("paths", "learn", "--tracks", str(f), "--out", str(tmp_path / "p.json"))
    assert res.returncode == 1
    assert problem in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "p.json").exists()


def test_a_folder_that_is_not_a_suite(tmp_path: Path) -> None:
    res = vtwin("paths", "learn", "--suite", str(tmp_path), "--out", str(tmp_path / "p.json"))
    assert res.returncode == 1 and "not a twin suite" in res.stderr


@pytest.mark.slow
def test_learned_from_ordinary_traffic_on_the_twin(tmp_path: Path) -> None:
    """Ten 30 s scenarios of our town's traffic (no video, 10 fps), tracked from noised truth
    boxes with no path map: routes found against the truth-built map and distance to the lane
    centres (measured: 11 of the 20 routes driven 10 times or more; median 0.27 m, p95 0.56 m;
    1 learned path that covers no route; on the twin whose vehicles enter and leave out of
    view, 8 of 21 routes found)."""
    pytest.importorskip("libsumo", reason="the twin needs the 'twin' extra")
    suite = tmp_path / "ordinary"
    res = vtwin(
        "twin",
        "suite",
        "--out",
        str(suite),
        "--scenarios",
        "10",
        "--duration",
        "30",
        "--no-video",
        "--seed",
        "5",
        "--collision-share",
        "0",
        "--workers",
        "2",
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    res = vtwin(
        "paths",
        "learn",
        "--suite",
        str(suite),
        "--out",
        str(tmp_path / "learned.json"),
        "--driven",
        "10",
        "--json",
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    c = json.loads(res.stdout)["compare"]
    assert c["routes_driven_enough"] >= 15
    assert c["found"] >= 0.35 * c["routes_driven_enough"]
    assert c["learned_to_lane_centre"]["median_m"] < 0.4
    assert c["learned_to_lane_centre"]["p95_m"] < 1.0
    assert len(c["learned_covering_no_route"]) <= 4
