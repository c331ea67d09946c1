"""``vtwin demo``: the whole distributed pipeline on a collision and a safe scenario, with pictures.

1. Builds (or reuses) our town and a two-scenario suite: one collision, one near miss, with
   four rendered camera videos each (``vtwin twin suite``), and the path maps (Alg. 1).
2. Starts the services as separate processes, as ``vtwin up`` does: a Zenoh router (listening
   on ``--listen``, default ``tcp/127.0.0.1:7447``, so outside clients can watch), the logger,
   the collision service and the tracker; then per scenario one detector per camera running
   the committed ONNX model on that camera's video in real time.
3. Subscribes to the tracks and to ``vtwin/**/collision`` like any client, printing warnings
   as they arrive, and afterwards asks the logger for the stored history.
4. Writes per scenario an annotated video — the four cameras with tracks and IDs, predicted
   paths coloured per hypothesis, collision probabilities, and a map — a Fig. 2-style PNG of
   the frames leading to the conflict, and ``summary.json`` (per scenario: true collisions,
   warned before contact or not, lead time, latency, messages stored).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from vtwin.common.jsonio import dumps
from vtwin.common.messages import CollisionMessage
from vtwin.common.pipeline import TickResult, tick_from_messages
from vtwin.common.progress import bar_disabled
from vtwin.common.site import SiteConfig
from vtwin.harness.annotate import mosaic, render_scenario
from vtwin.harness.scoring import ScenarioRun
from vtwin.models import model_path
from vtwin.services.bus import DEFAULT_ROUTER, Keys, ZenohOptions
from vtwin.services.history import query_history
from vtwin.services.signals import send, timeline
from vtwin.services.up import (
    ProcessGroup,
    UpOptions,
    child_env,
    mid_slot_start,
    start_detectors,
    start_services,
)
from vtwin.services.watch import Recorder
from vtwin.twin.pathbuild import suite_paths
from vtwin.twin.suite import SuiteOptions, generate_suite
from vtwin.twin.truth import ScenarioTruth

__all__ = ["add_parser", "demo_suite", "run", "run_demo"]

FPS = 20.0
DURATION_S = 12.0
DEMO_SEED = 7
# The demo's two scenarios are the original kind (a constant-speed pair timed to meet or
# nearly) among SUMO's own drivers; `vtwin twin suite` makes the other kinds.
DEMO_MIX = (("scripted", 1.0),)


def demo_suite(suite: Path, seed: int = DEMO_SEED, quiet: bool = True) -> Path:
    """The demo's two scenarios (our town, a collision and a near miss, 12 s at 20 fps, four
    1280x720 cameras) in ``suite``: built there unless a build of the same options is
    already there (a second ``vtwin demo`` into one folder reuses it)."""
    opts = SuiteOptions(
        out=suite,
        scenarios=2,
        seed=seed,
        duration=DURATION_S,
        fps=FPS,
        collision_share=0.5,
        progress=not quiet,
        mix=DEMO_MIX,
        drivers="perfect",
    )
    stamp = suite / "demo-options.json"
    wanted = {"seed": seed, "scenarios": 2, "duration": DURATION_S, "fps": FPS}
    if not (
        stamp.exists()
        and json.loads(stamp.read_text()) == wanted
        and (suite / "manifest.json").exists()
    ):
        generate_suite(opts)
        stamp.write_text(json.dumps(wanted))
    return suite


@dataclass
class LiveRun:
    """What one scenario's live run got: its start (epoch), the tracks and collision messages
    as received (arrival time, message), and the frames that did not reach the tracker's
    ticks as in a replay: dropped by a detector, late at the tracker, or moved by a clock
    correction (the tracker measured a camera's clock off ours); ``not_in_ticks`` counts every
    camera frame of the scenario that no published tick held, whatever the cause (0: the
    tracker saw what a replay of the same detections sees)."""

    start_at: float
    tracks: list[Any]
    collisions: list[Any]
    dropped: int
    late: int
    clock_corrected: int
    not_in_ticks: int


def _bus_run(
    out: Path,
    suite: Path,
    manifest: dict[str, Any],
    listen: str,
    model: Path | None,
    quiet: bool,
    alarm_p: float,
) -> tuple[dict[str, LiveRun], list[dict[str, Any]]]:
    """Run every scenario through the services; the messages each got, and the history."""
    site = SiteConfig.load(suite / "site.yaml")
    db = out / "collisions.sqlite"
    for f in (db, Path(f"{db}-wal"), Path(f"{db}-shm")):
        f.unlink(missing_ok=True)
    opts = UpOptions(site=suite / "site.yaml", listen=listen, db=db, model=model)
    group = ProcessGroup(child_env(listen), out / "logs")
    recorded: dict[str, LiveRun] = {}
    first_start = time.time()
    try:
        start_services(group, opts)
        with Recorder(site.site, listen) as rec:
            rec.wait_for_services(("tracker", "collision", "logger"))
            before = {"late": 0, "clock_corrected": 0, "frames_in_ticks": 0}
            for info in manifest["scenarios"]:
                sid, label = info["id"], info["label"]
                pairs = [(c.id, str(suite / sid / f"{c.id}.mp4")) for c in site.cameras]
                start_at = mid_slot_start(3.0, 1.0 / site.fps)  # detectors load the model meanwhile
                first_start = min(first_start, start_at)
                start_detectors(group, opts, pairs, start_at)
                # The scenario's signal states, stamped like its frames (as `vtwin up` does).
                send(
                    rec.session, Keys(site.site), timeline(suite / sid / "truth.msgpack", start_at)
                )
                n = int(round(info["duration_s"] * info["fps"]))
                bar = tqdm(
                    total=n,
                    desc=f"{label} scenario (live)",
                    disable=bar_disabled(not quiet),
                    file=sys.stderr,
                )
                warned: set[tuple[int, int]] = set()
                seen = 0
                while group.running("detector"):
                    time.sleep(0.1)
                    new_cols = rec.collisions_since(seen)
                    seen += len(new_cols)
                    done, _ = rec.counts()
                    bar.update(max(0, min(n, done) - bar.n))
                    for _, m in new_cols:
                        if m.p >= alarm_p and m.ids not in warned:
                            warned.add(m.ids)
                            # Always shown: --quiet hides progress, not warnings.
                            tqdm.write(
                                f"  WARNING {label} t={m.t - start_at:5.2f}s: tracks "
                                f"{m.ids[0]} and {m.ids[1]} p={m.p:.0%}, meeting in "
                                f"{m.in_s:.1f}s in zone {m.zone}",
                                file=sys.stderr,
                            )
                bar.close()
                bad = [c for c in group.children if c.role == "detector" and c.proc.returncode]
                if bad:
                    names = ", ".join(c.name for c in bad)
                    raise RuntimeError(f"detector(s) {names} failed; see {out / 'logs'}")
                group.stop(["detector"])
                time.sleep(1.2)  # the last tick reaches the collision service; final status
                tracker = _tracker_counts_since(rec, time.time())
                tracks, cols = rec.take()
                det = rec.status.counts("detector")
                rec.status.forget("detector")
                now = {k: tracker.get(k, 0) for k in before}
                recorded[sid] = LiveRun(
                    start_at,
                    tracks,
                    cols,
                    det.get("dropped", 0),
                    now["late"] - before["late"],
                    now["clock_corrected"] - before["clock_corrected"],
                    n * len(site.cameras) - (now["frames_in_ticks"] - before["frames_in_ticks"]),
                )
                before = now
            time.sleep(0.5)  # the logger commits every 100 ms
            history = query_history(
                site.site, ZenohOptions("client", (listen,)), {"since": f"{first_start - 1:.3f}"}
            )
    finally:
        group.stop_all()
    return recorded, history


def _tracker_counts_since(rec: Recorder, t: float, timeout_s: float = 5.0) -> dict[str, int]:
    """The tracker's counters from a status it sent at ``t`` (wall time) or later, waited for
    up to ``timeout_s`` (it sends one a second); the latest held if none came by then."""
    end = time.time() + timeout_s
    while time.time() < end:
        sent = [st.t for st in rec.status.statuses() if st.service == "tracker"]
        if sent and min(sent) >= t:
            break
        time.sleep(0.05)
    return rec.status.counts("tracker")


def stills_to_show(
    ticks: dict[int, TickResult], lead_up: list[int], alarm_p: float, fps: float, most: int = 8
) -> tuple[list[int], dict[int, str]]:
    """The frames of the scenario's picture: the first frame of every warning (each pair's
    first ``p >= alarm_p``), then the lead-up to the meeting, up to ``most``, in time order;
    and why each was chosen."""
    why: dict[int, str] = {}
    seen: set[tuple[int, int]] = set()
    for k in sorted(ticks):
        for r in ticks[k].risks:
            if r.p >= alarm_p and r.ids not in seen:
                seen.add(r.ids)
                why.setdefault(k, f"WARNING tracks {r.ids[0]}-{r.ids[1]} p {r.p:.0%}")
    chosen = sorted(why)[:most]
    near = int(round(0.25 * fps))
    for k in lead_up:  # fill up to six frames with the lead-up to the meeting
        if len(chosen) >= 6:
            break
        if all(abs(k - c) > near for c in chosen):
            chosen.append(k)
            why[k] = "before the meeting"
    chosen = sorted(chosen)
    return chosen, {k: why[k] for k in chosen}


def caption(img: np.ndarray, text: str) -> np.ndarray:
    """A frame with a caption bar above it."""
    bar = np.full((40, img.shape[1], 3), 30, np.uint8)
    colour = (80, 80, 255) if "WARNING" in text else (255, 255, 255)
    cv2.putText(bar, text, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.9, colour, 2, cv2.LINE_AA)
    return np.asarray(np.vstack([bar, img]), dtype=np.uint8)


def with_legend(img: np.ndarray, alarm_p: float) -> np.ndarray:
    """The picture with a legend strip below it."""
    lines = [
        "white dot + number: a track and its id; red line: where it goes in 0.5 s",
        "coloured lines: its predicted paths, one colour per hypothesis (camera tiles and map)",
        f"red X + %: a collision risk at or above the alarm threshold {alarm_p:.0%}; "
        "orange: below it",
    ]
    strip = np.full((24 + 34 * len(lines), img.shape[1], 3), 245, np.uint8)
    for k, line in enumerate(lines):
        cv2.putText(strip, line, (12, 36 + 34 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (20, 20, 20),
                    2, cv2.LINE_AA)  # fmt: skip
    return np.asarray(np.vstack([img, strip]), dtype=np.uint8)


def run_demo(
    out: Path,
    seed: int = DEMO_SEED,
    quiet: bool = False,
    listen: str = DEFAULT_ROUTER,
    model: Path | None = None,
) -> dict[str, Any]:
    """Suite, paths, the distributed run, annotated videos and PNGs, ``summary.json``."""
    from vtwin.common.detection import Detector
    from vtwin.models import default_model

    Detector(model or default_model())  # a bad model fails now, not after the build
    out.mkdir(parents=True, exist_ok=True)
    suite = demo_suite(out / "suite", seed, quiet)
    site = SiteConfig.load(suite / "site.yaml")
    path_map = suite_paths(suite, progress=not quiet)
    manifest = json.loads((suite / "manifest.json").read_text())
    alarm = site.thresholds.alarm_p
    recorded, history = _bus_run(out, suite, manifest, listen, model, quiet, alarm)

    reports = []
    for info in manifest["scenarios"]:
        sid, label = info["id"], info["label"]
        truth = ScenarioTruth.load(suite / sid / "truth.msgpack")
        run = ScenarioRun(site, path_map, info, truth, alarm)
        live = recorded[sid]
        start_at, tracks, cols = live.start_at, live.tracks, live.collisions
        by_t: dict[float, list[CollisionMessage]] = {}
        for _, m in cols:
            by_t.setdefault(m.t, []).append(m)
        ticks: dict[int, TickResult] = {}
        for _, tm in tracks:
            k = int(round((tm.t - start_at) * truth.fps))
            if 0 <= k < len(truth.frame_times):
                # Scenario time of the frame, exactly (not the float difference of epochs).
                t_rel = float(truth.frame_times[k])
                ticks[k] = tick_from_messages(tm, by_t.get(tm.t, []), t=t_rel)
        for k in sorted(ticks):
            run.score(k, float(ticks[k].t), ticks[k])
        # Fig. 2 style: six frames leading up to the (planned) meeting of the scripted pair.
        meet = (
            info["collisions"][0]["t"]
            if info["collisions"]
            else info["conflict"]["planned_meeting_t"]
        )
        n = len(truth.frame_times)
        lead_up = [
            int(np.clip(round((meet + d) * truth.fps), 0, n - 1))
            for d in (-3.0, -2.0, -1.5, -1.0, -0.5, 0.0)
        ]
        idx, why = stills_to_show(ticks, lead_up, alarm, truth.fps)
        video = out / f"{label}.mp4"
        stills = render_scenario(
            video,
            site,
            path_map,
            suite / sid,
            ticks,
            n,
            truth.fps,
            alarm,
            f"{label} {sid}",
            stills=idx,
            progress=not quiet,
        )
        shown = [
            caption(np.asarray(f, dtype=np.uint8), f"t = {k / truth.fps:5.2f} s  {why[k]}")
            for k, f in zip(idx, stills, strict=True)
        ]
        picture = out / f"{label}.png"
        cv2.imwrite(str(picture), with_legend(mosaic(shown, 2), alarm))
        lat = np.array([arrived - m.t for arrived, m in cols]) * 1e3
        end_t = start_at + info["duration_s"] + 1.0
        stored = sum(1 for r in history if start_at - 0.5 <= r["t"] <= end_t)
        rep = run.report()
        rep.update(
            {
                "video": str(video),
                "picture": str(picture),
                "ticks": len(tracks),
                "dropped_frames": live.dropped,
                "late_frames": live.late,
                "clock_corrected_frames": live.clock_corrected,
                "frames_not_in_ticks": live.not_in_ticks,
                "frames": len(truth.frame_times),
                "collision_messages": len(cols),
                "stored_in_logger": stored,
                "warned_track_pairs": sorted({tuple(m.ids) for _, m in cols if m.p >= alarm}),
                "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else None,
                "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else None,
            }
        )
        reports.append(rep)

    summary = {
        "twin": "SUMO town (zones A-D), 4 cameras at 20 fps; detections: the committed ONNX "
        "detector on the rendered videos; pipeline: router, detectors, tracker, collision and "
        "logger as separate processes over Zenoh",
        "alarm_p": alarm,
        "router": listen,
        "suite": str(suite),
        "paths": str(suite / "paths.json"),
        "database": str(out / "collisions.sqlite"),
        "logs": str(out / "logs"),
        "scenarios": reports,
    }
    (out / "summary.json").write_text(dumps(summary, indent=2))
    return summary


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "demo",
        help="the distributed pipeline on a collision and a safe scenario; videos and PNGs",
        description="Build path maps, run a collision and a safe near-miss scenario through "
        "tracking, prediction and collision assessment, and write annotated videos, PNGs and "
        "summary.json.",
    )
    p.add_argument("--out", type=Path, default=Path("vtwin-demo"), help="output folder")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help="random seed")
    p.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bars (warnings and the summary are printed anyway)",
    )
    p.add_argument(
        "--listen", default=DEFAULT_ROUTER, help="the router's endpoint (clients connect here)"
    )
    p.add_argument(
        "--model",
        type=model_path,
        default=None,
        help="ONNX detector, a file or a shipped model's name (default: vtwin)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    summary = run_demo(
        args.out, seed=args.seed, quiet=args.quiet, listen=args.listen, model=args.model
    )
    print(f"wrote {args.out}/summary.json")
    for sc in summary["scenarios"]:
        warned = sum(c["warned_before"] for c in sc["collisions"])
        leads = [f"{c['lead_s']:.2f}s" for c in sc["collisions"] if c["lead_s"]]
        print(
            f"  {sc['label']:>9}: {len(sc['collisions'])} true collision(s), "
            f"{warned} warned before contact (lead {', '.join(leads) or '-'}), "
            f"{sc['false_warning_pairs']} falsely warned pair(s), IDF1 {sc['idf1']:.2f}"
        )
        print(f"             video {sc['video']}  picture {sc['picture']}")
    return 0
