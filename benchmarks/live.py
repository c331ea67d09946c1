"""The whole distributed pipeline started on one twin scenario, for the live benchmarks
(``vtwin bench pipeline`` and ``vtwin bench soak``): the suite (made once, cached), a fresh
database, router + tracker + collision + logger, a session watching every status, then one
detector process per camera replaying the scenario's videos."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vtwin.common.site import DEFAULT_FPS, SiteConfig
from vtwin.services.bus import Keys, ZenohOptions, open_session, wait_for_services
from vtwin.services.watch import StatusStore

__all__ = [
    "CpuMeter",
    "LivePipeline",
    "busy_core",
    "bench_suite",
    "cpu_seconds",
    "live_pipeline",
    "memory_kib",
]

TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far, all its threads, seconds (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def memory_kib(pid: int) -> dict[str, int]:
    """A process's resident memory, KiB (Linux /proc): ``rss`` in all, of it ``private``
    (anonymous: heap, stacks, what a leak grows), ``file`` (code and mapped files) and
    ``shared`` (shared memory, e.g. Zenoh's segments of the processes it talks to)."""
    fields = {"VmRSS:": "rss", "RssAnon:": "private", "RssFile:": "file", "RssShmem:": "shared"}
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key = line.split(maxsplit=1)[0] if line else ""
        if key in fields:
            out[fields[key]] = int(line.split()[1])
    if "rss" not in out:
        raise RuntimeError(f"no VmRSS for pid {pid}")
    return out


def _machine_busy_s() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine so far, all cores (/proc/stat)."""
    vals = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
    return (sum(vals) - idle) / TICKS, sum(vals) / TICKS


class CpuMeter:
    """CPU time of named processes between :meth:`begin` and :meth:`end`, and the machine's."""

    def __init__(self, pids: dict[str, int]) -> None:
        self.pids = pids
        self._t0 = 0.0
        self._start: dict[str, float] = {}
        self._machine0 = (0.0, 0.0)

    def begin(self) -> None:
        self._t0 = time.perf_counter()
        self._start = {n: cpu_seconds(p) for n, p in self.pids.items()}
        self._machine0 = _machine_busy_s()

    def end(self) -> dict[str, Any]:
        """Per process its CPU seconds and its share of one core; ``cpu_share``: all of them
        over the window as a share of every core (0..1); ``machine_busy``: the whole
        machine's share, whatever ran."""
        wall = time.perf_counter() - self._t0
        used = {n: cpu_seconds(p) - self._start[n] for n, p in self.pids.items()}
        busy, total = _machine_busy_s()
        cores = os.cpu_count() or 1
        return {
            "window_s": round(wall, 2),
            "cores": cores,
            "cpu_s": {n: round(v, 2) for n, v in sorted(used.items())},
            "cpu_share": round(sum(used.values()) / (wall * cores), 3),
            "machine_busy": round(
                (busy - self._machine0[0]) / max(total - self._machine0[1], 1e-9), 3
            ),
        }


def busy_core() -> subprocess.Popen[bytes]:
    """A competing process that keeps one core busy (a spinning Python loop) until killed."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL)


SUBSTREAM = (640, 360)  # the bench scenario's sub-streams, as an IP camera's second stream


def bench_suite(cache: Path, fps: float = DEFAULT_FPS) -> Path:
    """The one-scenario, 12 s collision suite the live benchmarks replay, its cameras at
    ``fps``, with 640x360 sub-streams beside its videos (made once per rate)."""
    from vtwin.twin.pathbuild import suite_paths
    from vtwin.twin.suite import SuiteOptions, generate_suite

    out = cache / ("bench-pipeline-suite" + ("" if fps == DEFAULT_FPS else f"-{fps:g}fps"))
    manifest = out / "manifest.json"
    if not manifest.is_file() or "substream" not in json.loads(manifest.read_text()):
        generate_suite(
            SuiteOptions(out=out, scenarios=1, seed=7, duration=12.0, fps=fps,
                         collision_share=1.0, progress=False, mix=(("scripted", 1.0),),
                         drivers="perfect", substream=SUBSTREAM)
        )  # fmt: skip
    suite_paths(out, progress=False)
    return out


@dataclass
class LivePipeline:
    """What a live benchmark watches: the processes, every status seen, the scenario."""

    group: Any  # services.up.ProcessGroup
    store: StatusStore
    site: SiteConfig
    info: dict[str, Any]
    cameras: int
    start_at: float  # epoch of the replay's frame 0
    db: Path  # the logger's file

    def cpu_meter(self) -> CpuMeter:
        """A meter over every process of the pipeline, by name (``detector-cam1``, ...)."""
        return CpuMeter({c.name: c.proc.pid for c in self.group.running()})


@contextmanager
def live_pipeline(
    name: str,
    listen: str,
    cache: Path,
    loop: bool = False,
    lead_s: float = 4.0,
    model: Path | None = None,
    stream: str = "main",
    detectors: int | None = None,
    fps: float = DEFAULT_FPS,
) -> Iterator[LivePipeline]:
    """Start everything (database and logs under ``cache`` named ``name``), the detectors
    (``detectors`` processes, default one per camera) starting their replay of the cameras'
    ``stream`` (``main`` or ``sub``, cameras at ``fps``) ``lead_s`` seconds from now; stop
    every process on exit."""
    from vtwin.services.up import (
        ProcessGroup,
        UpOptions,
        child_env,
        start_detectors,
        start_services,
    )
    from vtwin.twin.truth import SUBSTREAM_DIR

    suite = bench_suite(cache, fps)
    info = json.loads((suite / "manifest.json").read_text())["scenarios"][0]
    site_file = suite / "site.yaml"
    site = SiteConfig.load(site_file)
    db = cache / f"{name}.sqlite"
    for f in (db, Path(f"{db}-wal"), Path(f"{db}-shm")):
        f.unlink(missing_ok=True)
    logs = cache / f"{name}-logs"
    opts = UpOptions(site=site_file, listen=listen, db=db, loop=loop, log_dir=logs, model=model,
                     detectors=detectors)  # fmt: skip
    group = ProcessGroup(child_env(listen), opts.log_dir)
    store = StatusStore(site.site)
    videos = suite / info["id"] / (SUBSTREAM_DIR if stream == "sub" else "")
    pairs = [(c.id, str(videos / f"{c.id}.mp4")) for c in site.cameras]
    try:
        start_services(group, opts)
        with open_session(ZenohOptions("client", (listen,))) as session:
            session.declare_subscriber(store.keyexpr, store.on_status)
            wait_for_services(session, Keys(site.site), ("tracker", "collision", "logger"))
            start_at = time.time() + lead_s
            start_detectors(group, opts, pairs, start_at)
            yield LivePipeline(group, store, site, info, len(pairs), start_at, db)
    finally:
        group.stop_all()
