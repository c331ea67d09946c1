"""``vtwin bench pipeline``: a 4-camera twin scenario replayed at 20 fps (``--fps``) in real
time through the whole distributed pipeline (router, detector processes running the committed
ONNX model, one per camera unless ``--detectors`` says fewer, tracker, collision service,
logger), measuring capture-to-collision-publish latency per tick (the collision service's own
measurement),
frames dropped by the detectors, frames too late for the tracker, each process's CPU time over
the replay (``cpu_share``: the pipeline's share of all the machine's cores) and its memory.
Then the same again with one core kept busy by a competing process (``loaded``), as on an edge
box that runs something else. ``--stream sub`` replays the cameras' 640x360 sub-streams instead
of their 1280x720 videos, ``main,sub`` both in one run. Before the runs and after them, the
bench times a fixed workload on the idle machine (``reference_ms_per_frame``: the run's model on
one thread, back to back on one fixed frame), so runs of different hours, on a machine whose
speed moves, can be compared by it. Linux (/proc)."""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from vtwin.benchmarks import add_json_argument, print_result
from vtwin.benchmarks.live import TICKS, busy_core, cpu_seconds, live_pipeline, memory_kib
from vtwin.common.detection import Detector, DetectorConfig
from vtwin.common.site import DEFAULT_FPS
from vtwin.models import model_path

__all__ = ["add_parser", "measure", "run"]


LISTEN = "tcp/127.0.0.1:7460"  # its own router, away from a running `vtwin up`


TARGET_P99_MS = 200.0  # capture to collision publish, with a core kept busy too
TARGET_CPU_SHARE = 0.5  # of every core, idle machine


def _run_once(
    listen: str, cache: Path, model: Path | None, stream: str, detectors: int | None, fps: float
) -> dict[str, Any]:
    with live_pipeline(
        "bench-pipeline", listen, cache, lead_s=4.0, model=model, stream=stream,
        detectors=detectors, fps=fps,
    ) as live:  # fmt: skip
        meter = live.cpu_meter()
        duration = float(live.info["duration_s"])
        # CPU over the replay itself (start-up, model loading and the tail left out).
        time.sleep(max(0.0, live.start_at + 1.0 - time.time()))
        meter.begin()
        time.sleep(max(0.0, live.start_at + duration - 0.5 - time.time()))
        cpu = meter.end()
        memory = {c.name: memory_kib(c.proc.pid) for c in live.group.running()}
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
    # Resident memory at the replay's end, each role's processes together (MiB): in all, and
    # of it private (heap and stacks; the libraries' pages are shared between processes).
    mem_by_role: dict[str, dict[str, float]] = {}
    for name, m in memory.items():
        r = mem_by_role.setdefault(name.split("-", 1)[0], {"rss": 0.0, "private": 0.0})
        r["rss"] += m["rss"] / 1024
        r["private"] += m.get("private", 0) / 1024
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
        "memory_mib_by_service": {
            r: {k: round(v, 1) for k, v in m.items()} for r, m in sorted(mem_by_role.items())
        },
    }


REFERENCE_FRAMES = 40  # a block; the reference is the median of five


def reference_ms(model: Path | None) -> float:
    """The machine's speed this hour: ``model`` (default: the committed one) on one thread, back
    to back on a fixed 640x360 frame, ms a frame (the median of five blocks)."""
    from vtwin.models import default_model

    det = Detector(model or default_model(), DetectorConfig(threads=1))
    frame = np.random.default_rng(0).integers(0, 256, (360, 640, 3), dtype=np.uint8)
    for _ in range(5):
        det(frame)
    blocks = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(REFERENCE_FRAMES):
            det(frame)
        blocks.append((time.perf_counter() - t0) * 1000 / REFERENCE_FRAMES)
    return round(statistics.median(blocks), 2)


def measure(
    listen: str = LISTEN,
    cache: Path | None = None,
    model: Path | None = None,
    loaded: bool = True,
    streams: tuple[str, ...] = ("main",),
    detectors: int | None = None,
    fps: float = DEFAULT_FPS,
) -> dict[str, Any]:
    """The pipeline (cameras at ``fps``) on an idle machine, then (``loaded``) again with one
    core kept busy by a competing process; the same figures for both, the second under
    ``loaded``. With several ``streams`` (``main``, ``sub``: the cameras' 640x360
    sub-streams), the first one's figures are at the top and each other's under ``streams``,
    all from this run."""
    from vtwin.models import default_model

    cache = cache or Path.home() / ".cache" / "vtwin"
    before = reference_ms(model)
    runs = {s: _stream_runs(listen, cache, model, s, detectors, loaded, fps) for s in streams}
    after = reference_ms(model)
    first = runs[streams[0]]
    out: dict[str, Any] = {
        "cameras": 4,
        "fps": fps,
        "model": (model or default_model()).name,
        "cores": os.cpu_count(),
        "stream": streams[0],
        "detector_processes": detectors or 4,
        "reference_ms_per_frame": {"before": before, "after": after},
        **first,
    }
    if len(streams) > 1:
        out["streams"] = {s: runs[s] for s in streams[1:]}
    out["targets"] = {"latency_ms_p99": TARGET_P99_MS, "dropped": 0, "cpu_share": TARGET_CPU_SHARE}
    return out


def _stream_runs(
    listen: str,
    cache: Path,
    model: Path | None,
    stream: str,
    detectors: int | None,
    loaded: bool,
    fps: float,
) -> dict[str, Any]:
    idle = _run_once(listen, cache, model, stream, detectors, fps)
    out: dict[str, Any] = dict(idle)
    if loaded:
        hog = busy_core()
        try:
            out["loaded"] = _run_once(listen, cache, model, stream, detectors, fps)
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
        help="a 4-camera scenario at 20 fps (--fps) in real time through the distributed pipeline",
    )
    add_json_argument(p)
    p.add_argument("--listen", default=LISTEN, help="the bench's router")
    p.add_argument(
        "--model",
        type=model_path,
        default=None,
        help="the detectors' ONNX model, a file or a shipped model's name (default: vtwin)",
    )
    p.add_argument(
        "--no-loaded", action="store_true", help="skip the second run with a core kept busy"
    )
    p.add_argument(
        "--stream",
        type=_streams,
        default=("main",),
        help="the cameras' main 1280x720 videos, their 640x360 sub-streams, or both in one "
        "run: main, sub, main,sub",
    )
    p.add_argument(
        "--detectors",
        type=int,
        default=None,
        help="detector processes, the four cameras shared out (default: one per camera)",
    )
    p.add_argument(
        "--fps",
        type=float,
        default=DEFAULT_FPS,
        help="the cameras' frame rate (a camera's stream set to 10 fps halves the detectors' "
        "work; a scenario at another rate is rendered once and kept)",
    )
    p.set_defaults(run=run)


def _streams(text: str) -> tuple[str, ...]:
    got = tuple(s.strip() for s in text.split(",") if s.strip())
    if not got or any(s not in ("main", "sub") for s in got) or len(set(got)) != len(got):
        raise argparse.ArgumentTypeError(f"must be main, sub or main,sub; got {text!r}")
    return got


def run(args: argparse.Namespace) -> int:
    if args.detectors is not None and not 1 <= args.detectors <= 4:
        raise ValueError(f"--detectors must be 1 to 4 processes, got {args.detectors}")
    if not 1 <= args.fps <= 120:
        raise ValueError(f"--fps must be 1 to 120 frames a second, got {args.fps:g}")
    if args.model is not None:
        Detector(args.model)  # a missing or unusable model fails now, not in the services
    result = measure(
        args.listen,
        model=args.model,
        loaded=not args.no_loaded,
        streams=args.stream,
        detectors=args.detectors,
        fps=args.fps,
    )
    print_result(result, args.json)
    return 0
