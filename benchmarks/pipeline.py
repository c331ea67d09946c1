"""``vtwin bench pipeline``: a 4-camera twin scenario replayed at 20 fps in real time through the
whole distributed pipeline (router, four detector processes running the committed ONNX model,
tracker, collision service, logger), measuring capture-to-collision-publish latency per tick
(the collision service's own measurement), frames dropped by the detectors, frames too late
for the tracker, and each process's CPU time over the replay (``cpu_share``: the pipeline's
share of all the machine's cores). Then the same again with one core kept busy by a competing
process (``loaded``), as on an edge box that runs something else. Linux (/proc)."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

from vtwin.benchmarks import add_json_argument, print_result
from vtwin.benchmarks.live import TICKS, busy_core, cpu_seconds, live_pipeline

__all__ = ["add_parser", "measure", "run"]


LISTEN = "tcp/127.0.0.1:7460"  # its own router, away from a running `vtwin up`


TARGET_P99_MS = 200.0  # capture to collision publish, with a core kept busy too
TARGET_CPU_SHARE = 0.5  # of every core, idle machine


def _run_once(listen: str, cache: Path, model: Path | None) -> dict[str, Any]:
    with live_pipeline("bench-pipeline", listen, cache, lead_s=4.0, model=model) as live:
        meter = live.cpu_meter()
        duration = float(live.info["duration_s"])
        # CPU over the replay itself (start-up, model loading and the tail left out).
        time.sleep(max(0.0, live.start_at + 1.0 - time.time()))
        meter.begin()
        time.sleep(max(0.0, live.start_at + duration - 0.5 - time.time()))
        cpu = meter.end()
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
    by_role: dict[str, float] = {}
    for name, used in cpu["cpu_s"].items():
        role = name.split("-", 1)[0]
        by_role[role] = by_role.get(role, 0.0) + used
    return {
        "keeps_up": dropped + late == 0 and p99 <= TARGET_P99_MS,
        "dropped_frames": dropped,
        "late_frames": late,
        "frames": frames,
        "expected_frames": expected,
        "ticks": trk.counts.get("ticks", 0),
        "latency_ms_p50": round(p50, 1),
        "latency_ms_p99": round(p99, 1),
        "latency_ticks": col.counts.get("latency_n", 0),
        "collision_messages": col.counts.get("published", 0),
        "cpu_share": cpu["cpu_share"],
        "machine_busy": cpu["machine_busy"],
        # Each role's CPU as a share of one core (detectors: all of them together).
        "cpu_cores_by_service": {
            r: round(v / cpu["window_s"], 3) for r, v in sorted(by_role.items())
        },
        "cpu_s": cpu["cpu_s"],
        "window_s": cpu["window_s"],
    }


def measure(
    listen: str = LISTEN, cache: Path | None = None, model: Path | None = None, loaded: bool = True
) -> dict[str, Any]:
    """The pipeline on an idle machine, then (``loaded``) again with one core kept busy by a
    competing process; the same figures for both, the second under ``loaded``."""
    from vtwin.models import default_model

    cache = cache or Path.home() / ".cache" / "vtwin"
    idle = _run_once(listen, cache, model)
    out: dict[str, Any] = {
        "cameras": 4,
        "fps": 20.0,
        "model": (model or default_model()).name,
        "cores": os.cpu_count(),
        **idle,
    }
    if loaded:
        hog = busy_core()
        try:
            out["loaded"] = _run_once(listen, cache, model)
            out["loaded"]["competitor_cpu_cores"] = round(
                cpu_seconds(hog.pid) / max(1e-9, time.time() - _started(hog.pid)), 2
            )
        finally:
            hog.kill()
            hog.wait()
    out["meets_target"] = (
        idle["keeps_up"]
        and idle["cpu_share"] <= TARGET_CPU_SHARE
        and (not loaded or out["loaded"]["keeps_up"])
    )
    out["targets"] = {"latency_ms_p99": TARGET_P99_MS, "dropped": 0, "cpu_share": TARGET_CPU_SHARE}
    return out


def _started(pid: int) -> float:
    """Epoch a process started at (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    boot = next(
        float(line.split()[1])
        for line in Path("/proc/stat").read_text().splitlines()
        if line.startswith("btime")
    )
    return boot + int(fields[19]) / TICKS


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "pipeline",
        help="a 4-camera scenario at 20 fps in real time through the distributed pipeline",
    )
    add_json_argument(p)
    p.add_argument("--listen", default=LISTEN, help="the bench's router")
    p.add_argument(
        "--model", type=Path, default=None, help="the detectors' ONNX model (default: ours)"
    )
    p.add_argument(
        "--no-loaded", action="store_true", help="skip the second run with a core kept busy"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print_result(measure(args.listen, model=args.model, loaded=not args.no_loaded), args.json)
    return 0
