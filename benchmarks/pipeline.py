"""``vtwin bench pipeline``: a 4-camera twin scenario replayed at 20 fps in real time through the
whole distributed pipeline (router, four detector processes running the committed ONNX model,
tracker, collision service, logger), measuring capture-to-collision-publish latency per tick
(the collision service's own measurement), frames dropped by the detectors and frames too
late for the tracker."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from services.bus import Keys, ZenohOptions, open_session, wait_for_services
from services.watch import StatusStore

__all__ = ["run"]


def _suite(cache: Path) -> Path:
    from services.evaluate import EvalOptions, load_paths
    from twin.suite import SuiteOptions, generate_suite

    out = cache / "bench-pipeline-suite"
    if not (out / "manifest.json").is_file():
        generate_suite(
            SuiteOptions(out=out, scenarios=1, seed=7, duration=12.0, fps=20.0,
                         collision_share=1.0, progress=False)
        )  # fmt: skip
    load_paths(EvalOptions(suite=out, progress=False))
    return out


def run(listen: str = "tcp/127.0.0.1:7460", cache: Path | None = None) -> dict[str, Any]:
    from services.up import ProcessGroup, UpOptions, child_env, start_detectors, start_services

    cache = cache or Path.home() / ".cache" / "vtwin"
    suite = _suite(cache)
    manifest = json.loads((suite / "manifest.json").read_text())
    info = manifest["scenarios"][0]
    site_file = suite / "site.yaml"
    from common.site import SiteConfig

    site = SiteConfig.load(site_file)
    db = cache / "bench-pipeline.sqlite"
    for f in (db, Path(f"{db}-wal"), Path(f"{db}-shm")):
        f.unlink(missing_ok=True)
    opts = UpOptions(site=site_file, listen=listen, db=db, log_dir=cache / "bench-pipeline-logs")
    group = ProcessGroup(child_env(listen), opts.log_dir)
    store = StatusStore(site.site)
    pairs = [(c.id, str(suite / info["id"] / f"{c.id}.mp4")) for c in site.cameras]
    try:
        start_services(group, opts)
        with open_session(ZenohOptions("client", (listen,))) as session:
            session.declare_subscriber(store.keyexpr, store.on_status)
            wait_for_services(session, Keys(site.site), ("tracker", "collision", "logger"))
            start_detectors(group, opts, pairs, time.time() + 4.0)
            while group.running("detector"):
                time.sleep(0.2)
            time.sleep(2.5)  # two status periods: the final counts
    finally:
        group.stop_all()
    latest = store.statuses()
    det = [s for s in latest if s.service == "detector"]
    trk = next(s for s in latest if s.service == "tracker")
    col = next(s for s in latest if s.service == "collision")
    frames = sum(s.counts.get("frames", 0) for s in det)
    dropped = sum(s.counts.get("dropped", 0) for s in det)
    late = trk.counts.get("late", 0)
    expected = len(pairs) * int(round(info["duration_s"] * info["fps"]))
    p50 = col.counts.get("latency_us_p50", 0) / 1000
    p99 = col.counts.get("latency_us_p99", 0) / 1000
    return {
        "cameras": len(pairs),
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
