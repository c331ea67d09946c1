"""The distributed pipeline: real processes, real Zenoh sessions on 127.0.0.1, the committed ONNX
model on rendered twin videos, a real SQLite file."""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.realtime]

REPO = Path(__file__).resolve().parents[2]

from tests.integration.conftest import (  # noqa: E402
    detector_log_counts,
    free_endpoint,
    in_process_collisions,
)


def descendants(pid: int) -> set[int]:
    """PIDs of every process below ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(d.name))
    out: set[int] = set()
    todo = [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _collision_scenario(suite: Path) -> dict:
    manifest = json.loads((suite / "manifest.json").read_text())
    return next(s for s in manifest["scenarios"] if s["label"] == "collision")


def _truth_pair(suite: Path, info: dict, tracks: list, cols: list, start: float) -> dict:
    """Per collision message with p >= 0.5: the truth pair it names (or None), by matching
    tracks to true vehicles within 3 m at the same frame."""
    from vtwin.common.evaluation import assign_frame
    from vtwin.twin.truth import ScenarioTruth

    truth = ScenarioTruth.load(suite / info["id"] / "truth.msgpack")
    by_t = {round(m.t, 6): m for _, m in tracks}
    names: dict[tuple[int, int], tuple[str, str] | None] = {}
    first: dict[tuple[str, str], float] = {}
    for _, c in cols:
        if c.p < 0.5:
            continue
        tm = by_t.get(round(c.t, 6))
        if tm is None:
            continue
        k = int(round((c.t - start) * truth.fps))
        vi, pose = truth.frame(k)
        ids = np.array([tr.id for tr in tm.tracks])
        xy = np.array([tr.xy for tr in tm.tracks]).reshape(-1, 2)
        r, cc = assign_frame(pose[:, :2], xy, 3.0)
        to_truth = {int(ids[j]): truth.vehicles[int(vi[i])].vid for i, j in zip(r, cc, strict=True)}
        a, b = to_truth.get(c.ids[0]), to_truth.get(c.ids[1])
        pair = tuple(sorted((a, b))) if a and b else None
        names[c.ids] = pair
        if pair is not None:
            first.setdefault(pair, float(truth.frame_times[k]))
    return {"names": names, "first_warning": first}


def test_end_to_end_warns_the_true_pair_before_contact_stores_it_and_stops_cleanly(
    bus_suite: Path, tmp_path: Path
) -> None:
    """vtwin up on a twin collision scenario: a warning for the true pair on vtwin/**/collision
    before first contact, the same messages in the logger's database and history, and on
    SIGTERM every process it started is gone within a few seconds."""
    from vtwin.common.messages import decode_detections
    from vtwin.services.bus import ZenohOptions
    from vtwin.services.history import query_history
    from vtwin.services.watch import Recorder

    info = _collision_scenario(bus_suite)
    contact = info["collisions"][0]["t"]
    endpoint = free_endpoint()
    db = tmp_path / "log.sqlite"
    cmd = [
        sys.executable, "-m", "vtwin.cli", "up", "--site", str(bus_suite / "site.yaml"),
        "--sources", str(bus_suite / info["id"]), "--listen", endpoint, "--db", str(db),
        "--log-dir", str(tmp_path / "logs"), "--quiet", "--start-delay", "5",
        "--replay-speed", "0.5",
    ]  # fmt: skip
    with open(tmp_path / "up.log", "wb") as out:
        up = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
    starts: list[float] = []
    classes: set[str] = set()

    def detections(sample: Any) -> None:
        msg = decode_detections(sample.payload.to_bytes())
        starts.append(msg.t)
        classes.update((msg.classes or {}).values())

    try:
        with Recorder("twin", endpoint) as rec:
            rec.session.declare_subscriber("vtwin/twin/cam/*/detections", detections)
            n_frames = int(info["duration_s"] * info["fps"])
            deadline = time.time() + 150
            procs: set[int] = set()
            last = (0, time.time())  # ticks seen, and when that count last grew
            while time.time() < deadline and len(rec.tracks) < n_frames:
                procs |= descendants(up.pid)
                if len(rec.tracks) > last[0]:
                    last = (len(rec.tracks), time.time())
                elif last[0] and time.time() - last[1] > 5.0:
                    break  # ticks stopped: the clip is over
                time.sleep(0.2)
            time.sleep(1.0)
            tracks, cols = rec.take()
            history = query_history("twin", ZenohOptions("client", (endpoint,)), {})
            procs |= descendants(up.pid)
        # A tick is missing only where every camera dropped that frame (replayed at half speed
        # so a busy 2-core machine drops few; the detectors' logs count what they dropped).
        dropped = detector_log_counts(tmp_path / "logs")[1]
        assert len(tracks) >= n_frames - 2 - dropped, f"{len(tracks)} ticks of {n_frames}"
        start = min(starts)
        # The detectors name the classes of their boxes (fusion places a bus by its class).
        assert classes and classes <= {"car", "van", "bus"}, classes
        named = _truth_pair(bus_suite, info, tracks, cols, start)
        first = named["first_warning"].get(("s0", "s1"))
        assert first is not None, f"no warning for the true pair; warned {named['names']}"
        assert first < contact, f"first warning at {first:.2f} s, contact at {contact:.2f} s"
        # Every message the client saw is in the database once, and history returns them.
        sent = {(round(m.t, 6), m.ids) for _, m in cols}
        with sqlite3.connect(db) as con:
            rows = con.execute("SELECT t, a, b FROM collision").fetchall()
        stored = {(round(t, 6), (a, b)) for t, a, b in rows}
        assert len(rows) == len(stored)
        assert sent <= stored
        assert {(round(r["t"], 6), tuple(r["ids"])) for r in history} == stored
        pair_hist = query_history(
            "twin",
            ZenohOptions("client", (endpoint,)),
            {"pair": f"{cols[0][1].ids[0]},{cols[0][1].ids[1]}"},
        )
        assert pair_hist and all(tuple(r["ids"]) == cols[0][1].ids for r in pair_hist)
        assert len(procs) >= 8  # router, logger, collision, tracker and 4 detectors
    finally:
        t0 = time.time()
        up.send_signal(signal.SIGTERM)
        try:
            up.wait(timeout=20)
        except subprocess.TimeoutExpired:
            up.kill()
            raise
    took = time.time() - t0
    assert up.returncode == 0, (tmp_path / "up.log").read_text()
    assert took < 10, f"vtwin up took {took:.1f} s to stop"
    left = [p for p in procs if alive(p)]
    assert not left, f"processes left after SIGTERM: {left}"


# Turn counts a previous run kept: the tracker reads them at start and keeps them.
SEEN_TURNS = {"C:B2Cs>Cn2Cnn": 2.0}


def _distributed_run(
    bus_suite: Path, info: dict[str, Any], tmp_path: Path, speed: float = 0.5
) -> tuple[list[Any], float, int, dict[str, int]]:
    """``vtwin up`` on the scenario at half speed, to the end, its tracker starting from
    :data:`SEEN_TURNS`: the collision messages a client got, the capture time of frame 0,
    frames the detectors dropped, the tracker's counters."""
    from vtwin.common.messages import decode_detections
    from vtwin.services.watch import Recorder

    endpoint = free_endpoint()
    tmp_path.mkdir(parents=True, exist_ok=True)
    seed = {"format": "vtwin-turn-counts", "version": 1, "site": "twin", "counts": SEEN_TURNS}
    (tmp_path / "turns.json").write_text(json.dumps(seed))
    cmd = [
        sys.executable, "-m", "vtwin.cli", "up", "--site", str(bus_suite / "site.yaml"),
        "--sources", str(bus_suite / info["id"]), "--listen", endpoint,
        "--db", str(tmp_path / "log.sqlite"), "--log-dir", str(tmp_path / "logs"), "--quiet",
        "--exit-when-done", "--start-delay", "5", "--replay-speed", str(speed),
        # A detector that falls behind (this VM's speed moves by half from hour to hour) keeps
        # its frames, and the tracker waits for them, instead of either dropping any.
        "--queue", "60", "--max-wait-ms", "5000", "--stall-s", "5",
        "--turn-counts", str(tmp_path / "turns.json"),
    ]  # fmt: skip
    starts: list[float] = []
    # The router first: a client session waits until it reaches one.
    up = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    try:
        with Recorder("twin", endpoint) as rec:
            rec.session.declare_subscriber(
                "vtwin/twin/cam/*/detections",
                lambda s: starts.append(decode_detections(s.payload.to_bytes()).t),
            )
            assert up.wait(timeout=120) == 0
            time.sleep(0.5)
            _, cols = rec.take()
            counts = rec.status.counts("tracker")
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGTERM)
            up.wait(timeout=20)
    return cols, min(starts), detector_log_counts(tmp_path / "logs")[1], counts


def test_distributed_run_warns_the_same_pairs_as_the_in_process_run(
    bus_suite: Path, tmp_path: Path
) -> None:
    """Same scenario, same model, same code: the services over Zenoh and the in-process replay
    give the same collision messages when no frame was dropped, late, waited out or never
    received (and the tracker keeps the turn counts it started from, adding those the
    in-process tracker stage saw).
    Replayed at half speed (capture times stay the video's), each detector keeping 3 s of
    frames and the tracker waiting up to 5 s for a slow or silent camera, so a detector that
    falls behind on a busy 2-core machine loses nothing. A run where the tracker still had to
    close a slot without some camera's frame (its status counts it) is not comparable and is
    run once more at quarter speed, and fails if that happens again."""
    from vtwin.common.site import SiteConfig

    info = _collision_scenario(bus_suite)
    cameras = len(SiteConfig.load(bus_suite / "site.yaml").cameras)
    ticks = int(info["duration_s"] * info["fps"])
    frames_sent = cameras * ticks
    for attempt in range(2):
        # The rerun at quarter speed: this VM's speed varies by half from hour to hour.
        speed = 0.5 if attempt == 0 else 0.25
        cols, start, dropped, counts = _distributed_run(
            bus_suite, info, tmp_path / f"{attempt}", speed
        )
        # Frames that never reached the tracker count too: a camera whose first frames went
        # out before the tracker knew it was up is not waited for (seen once on a loaded run).
        unseen = frames_sent - counts.get("received", 0)
        missed = dropped + counts.get("late", 0) + counts.get("timed_out", 0) + max(unseen, 0)
        if not missed:
            break
    else:
        pytest.fail(f"frames dropped ({dropped}) or slots incomplete ({counts}) twice")
    assert counts.get("ticks") == ticks, counts
    turns: dict[str, float] = {}
    local = in_process_collisions(bus_suite, info, start, turns, SEEN_TURNS)
    dist = sorted((round(m.t - start, 3), m.ids, round(m.p, 9)) for _, m in cols)
    here = sorted((round(m.t - start, 3), m.ids, round(m.p, 9)) for m in local)
    assert dist == here, counts
    warned_dist = {m.ids for _, m in cols if m.p >= 0.5}
    warned_here = {m.ids for m in local if m.p >= 0.5}
    assert warned_dist == warned_here and warned_here
    # The counts it started from are kept, and those it added are the in-process stage's
    # (tracks whose last weights settled on a path; on this short scenario often none).
    kept = json.loads((tmp_path / f"{attempt}" / "turns.json").read_text())["counts"]
    assert kept == turns and all(kept[p] >= n for p, n in SEEN_TURNS.items())


def test_vtwin_up_scales_to_an_eight_camera_twin_site(tmp_path: Path) -> None:
    """An 8-camera site served by two detector processes of four cameras each (--detectors 2):
    every camera reported up by the tracker, each by its own status, tracks published, one
    tick a frame of the site's 10 fps cameras; quarter-speed replay so eight cameras fit on a
    2-core machine."""
    from vtwin.services.watch import Recorder
    from vtwin.twin.pathbuild import PathBuildOptions, build_paths
    from vtwin.twin.suite import SuiteOptions, generate_suite

    suite = tmp_path / "suite8"
    generate_suite(
        SuiteOptions(out=suite, cameras=8, scenarios=1, seed=3, duration=4.0, fps=10.0,
                     width=640, height=360, collision_share=0.0, progress=False)
    )  # fmt: skip
    build_paths(
        PathBuildOptions(site=suite / "site.yaml", out=suite / "paths.json", progress=False)
    )
    endpoint = free_endpoint()
    cmd = [
        sys.executable, "-m", "vtwin.cli", "up", "--site", str(suite / "site.yaml"),
        "--cameras", "8", "--sources", str(suite / "s000"), "--listen", endpoint,
        "--db", str(tmp_path / "log.sqlite"), "--log-dir", str(tmp_path / "logs"), "--quiet",
        "--exit-when-done", "--start-delay", "6", "--replay-speed", "0.25",
        "--queue", "40", "--max-wait-ms", "5000", "--detectors", "2",
    ]  # fmt: skip
    up = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    seen_up: set[str] = set()
    serving: dict[str, int] = {}
    try:
        with Recorder("twin", endpoint) as rec:
            deadline = time.time() + 90
            while up.poll() is None and time.time() < deadline:
                for st in rec.status.statuses():
                    if st.service == "tracker":
                        seen_up |= {c for c, v in st.cams.items() if v == "up"}
                    if st.service == "detector":
                        for c in st.cams:
                            serving[c] = st.counts.get("cameras_in_process", 0)
                time.sleep(0.2)
            tracks, _ = rec.take()
            counts = rec.status.counts("tracker")
        assert up.wait(timeout=30) == 0
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGTERM)
            up.wait(timeout=20)
    assert seen_up == {f"cam{k}" for k in range(1, 9)}
    # The site's cameras run at 10 fps: the tracker ticks once a frame, 4 s x 10.
    assert counts.get("ticks") == 40, counts
    assert len(tracks) >= 30
    assert serving == {f"cam{k}": 4 for k in range(1, 9)}
    logs = sorted(p.name for p in (tmp_path / "logs").glob("detector-*.log"))
    assert logs == ["detector-cam1+cam2+cam3+cam4.log", "detector-cam5+cam6+cam7+cam8.log"]
