"""``vtwin bench soak``: the whole distributed pipeline (router, four detectors on looping twin
videos at 20 fps in real time, tracker, collision service, logger) for ``--duration`` seconds
(default 300). Prints per process the resident memory (VmRSS) after a warm-up and at the end,
its growth (over the whole measured time and over its second half, which tells memory that
levels off from memory that keeps growing), the growth of its private memory alone (shared
memory, such as the Zenoh segments a router maps from the processes it forwards for, is
bounded by their size and grows as their pages are first touched), samples between, its CPU
over the measured time,
every queue's high-water mark, frames dropped and late, and collision messages published
against stored (the logger's file); the target is < 5% growth and nothing lost.
`vtwin bench soak --minutes 60` is the hour-long run."""

from __future__ import annotations

import argparse
import sqlite3
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from vtwin.benchmarks import add_json_argument, print_result
from vtwin.benchmarks.live import live_pipeline, memory_kib
from vtwin.common.progress import bar_disabled

__all__ = ["add_parser", "measure", "run"]


LISTEN = "tcp/127.0.0.1:7461"  # its own router, away from a running `vtwin up`
DURATION_S = 300.0
WARMUP_S = 20.0
TARGET_GROWTH = 0.05  # resident memory after warm-up, per process


def measure(
    duration_s: float = DURATION_S,
    warmup_s: float = WARMUP_S,
    listen: str = LISTEN,
    cache: Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    cache = cache or Path.home() / ".cache" / "vtwin"
    with live_pipeline("bench-soak", listen, cache, loop=True, lead_s=2.0) as live:
        group = live.group
        time.sleep(2.0 + warmup_s)
        start_mem = {c.name: memory_kib(c.proc.pid) for c in group.running()}
        start = {n: m["rss"] for n, m in start_mem.items()}
        meter = live.cpu_meter()
        meter.begin()
        t0 = time.time()
        series: list[dict[str, Any]] = []
        every = max(5.0, duration_s / 30.0)
        next_sample = 0.0
        with tqdm(
            total=int(duration_s), unit="s", desc="soak", disable=bar_disabled(progress)
        ) as bar:
            while (left := t0 + duration_s - time.time()) > 0:
                if (now := time.time() - t0) >= next_sample:
                    mem = {c.name: memory_kib(c.proc.pid) for c in group.running()}
                    series.append(
                        {
                            "t_s": round(now, 1),
                            "rss_kib": {n: m["rss"] for n, m in mem.items()},
                            "private_kib": {n: m.get("private", 0) for n, m in mem.items()},
                            "shared_kib": {n: m.get("shared", 0) for n, m in mem.items()},
                        }
                    )
                    next_sample += every
                time.sleep(min(1.0, left))
                bar.n = int(time.time() - t0)
                bar.refresh()
        end_mem = {c.name: memory_kib(c.proc.pid) for c in group.running()}
        end = {n: m["rss"] for n, m in end_mem.items()}
        cpu = meter.end()
        group.stop(("detector",))
        time.sleep(3.0)  # the last ticks through, then the final status counts
        statuses = live.store.statuses()
        alive = sorted(c.name for c in group.running())
        db = live.db
    info = live.info
    growth = {n: round((end[n] - start[n]) / start[n], 4) for n in start if n in end}
    mid = next((s["rss_kib"] for s in series if s["t_s"] >= duration_s / 2), start)
    growth_half = {n: round((end[n] - mid[n]) / mid[n], 4) for n in mid if n in end}
    private = {
        n: round((end_mem[n]["private"] - m["private"]) / max(m["private"], 1), 4)
        for n, m in start_mem.items()
        if n in end_mem and "private" in m and "private" in end_mem[n]
    }
    with sqlite3.connect(db) as con:
        stored = con.execute("SELECT COUNT(*) FROM collision").fetchone()[0]
    dets = [s for s in statuses if s.service == "detector"]
    counts = {f"{s.service}/{s.instance}": s.counts for s in statuses}
    trk = next((s for s in statuses if s.service == "tracker"), None)
    col = next((s for s in statuses if s.service == "collision"), None)
    return {
        "duration_s": duration_s,
        "cameras": live.cameras,
        "fps": info["fps"],
        "processes_alive_at_end": alive,
        "rss_kib_start": start,
        "rss_kib_end": end,
        "rss_growth": growth,
        "max_rss_growth": max(growth.values()) if growth else None,
        "rss_growth_second_half": growth_half,
        "private_growth": private,
        "kib_start": start_mem,
        "kib_end": end_mem,
        "rss_kib_series": series,
        "target_growth": TARGET_GROWTH,
        "cpu_cores": {n: round(v / cpu["window_s"], 3) for n, v in cpu["cpu_s"].items()},
        "cpu_share": cpu["cpu_share"],
        "queue_high": {
            f"{s.service}/{s.instance}": s.counts.get("queue_high", 0) for s in statuses
        },
        "frames_dropped": sum(s.counts.get("dropped", 0) for s in dets),
        "frames_late": trk.counts.get("late", 0) if trk else None,
        "collision_published": col.counts.get("published", 0) if col else 0,
        "collision_stored": stored,
        "meets_target": bool(growth)
        and max(growth.values()) < TARGET_GROWTH
        and col is not None
        and col.counts.get("published", 0) == stored,
        "queued_at_end": {f"{s.service}/{s.instance}": s.counts.get("queued", 0) for s in statuses},
        "tracker": {k: trk.counts.get(k, 0) for k in ("received", "dropped", "late", "ticks")}
        if trk
        else {},
        "collision_latency_ms_p50": col.counts.get("latency_us_p50", 0) / 1000 if col else None,
        "collision_latency_ms_p99": col.counts.get("latency_us_p99", 0) / 1000 if col else None,
        "queues_and_counters": counts,
    }


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "soak",
        help="the pipeline on looping 4-camera videos for minutes: memory growth and queues",
    )
    add_json_argument(p)
    p.add_argument("--duration", type=float, default=DURATION_S, help="seconds measured")
    p.add_argument(
        "--minutes", type=float, default=None, help="minutes measured (instead of --duration)"
    )
    p.add_argument("--warmup", type=float, default=WARMUP_S, help="seconds before the first RSS")
    p.add_argument("--listen", default=LISTEN, help="the bench's router")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    duration = args.duration if args.minutes is None else args.minutes * 60.0
    if not duration > 0:
        raise ValueError(f"the soak must measure more than 0 s, got {duration:g}")
    result = measure(duration, args.warmup, args.listen, progress=not args.json)
    print_result(result, args.json)
    return 0
