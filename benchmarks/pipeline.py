"""``vtwin bench pipeline``: a 4-camera twin scenario replayed at 20 fps in real time through the
whole distributed pipeline (router, four detector processes running the committed ONNX model,
tracker, collision service, logger), measuring capture-to-collision-publish latency per tick
(the collision service's own measurement), frames dropped by the detectors and frames too
late for the tracker."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from vtwin.benchmarks import add_json_argument, print_result
from vtwin.benchmarks.live import live_pipeline

__all__ = ["add_parser", "measure", "run"]


LISTEN = "tcp/127.0.0.1:7460"  # its own router, away from a running `vtwin up`


def measure(listen: str = LISTEN, cache: Path | None = None) -> dict[str, Any]:
    cache = cache or Path.home() / ".cache" / "vtwin"
    with live_pipeline("bench-pipeline", listen, cache, lead_s=4.0) as live:
        while live.group.running("detector"):
            time.sleep(0.2)
        time.sleep(2.5)  # two status periods: the final counts
    info, store, cameras = live.info, live.store, live.cameras
    latest = store.statuses()
    det = [s for s in latest if s.service == "detector"]
    trk = next(s for s in latest if s.service == "tracker")
    col = next(s for s in latest if s.service == "collision")
    frames = sum(s.counts.get("frames", 0) for s in det)
    dropped = sum(s.counts.get("dropped", 0) for s in det)
    late = trk.counts.get("late", 0)
    expected = cameras * int(round(info["duration_s"] * info["fps"]))
    p50 = col.counts.get("latency_us_p50", 0) / 1000
    p99 = col.counts.get("latency_us_p99", 0) / 1000
    return {
        "cameras": cameras,
        "fps": info["fps"],
        "keeps_up": dropped + late <= 0.01 * expected and p99 < 1000.0,
        "dropped_frames": dropped,
        "late_frames": late,
        "frames": frames,
        "expected_frames": expected,
        "ticks": trk.counts.get("ticks", 0),
        "latency_ms_p50": round(p50, 1),
        "latency_ms_p99": round(p99, 1),
        "latency_ticks": col.counts.get("latency_n", 0),
        "collision_messages": col.counts.get("published", 0),
    }


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "pipeline",
        help="a 4-camera scenario at 20 fps in real time through the distributed pipeline",
    )
    add_json_argument(p)
    p.add_argument("--listen", default=LISTEN, help="the bench's router")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print_result(measure(args.listen), args.json)
    return 0
