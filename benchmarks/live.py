"""The whole distributed pipeline started on one twin scenario, for the live benchmarks
(``vtwin bench pipeline`` and ``vtwin bench soak``): the suite (made once, cached), a fresh
database, router + tracker + collision + logger, a session watching every status, then one
detector process per camera replaying the scenario's videos."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vtwin.common.site import SiteConfig
from vtwin.services.bus import Keys, ZenohOptions, open_session, wait_for_services
from vtwin.services.watch import StatusStore

__all__ = ["LivePipeline", "bench_suite", "live_pipeline"]


def bench_suite(cache: Path) -> Path:
    """The one-scenario, 12 s collision suite the live benchmarks replay (made once)."""
    from vtwin.twin.pathbuild import suite_paths
    from vtwin.twin.suite import SuiteOptions, generate_suite

    out = cache / "bench-pipeline-suite"
    if not (out / "manifest.json").is_file():
        generate_suite(
            SuiteOptions(out=out, scenarios=1, seed=7, duration=12.0, fps=20.0,
                         collision_share=1.0, progress=False, mix=(("scripted", 1.0),),
                         drivers="perfect")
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


@contextmanager
def live_pipeline(
    name: str, listen: str, cache: Path, loop: bool = False, lead_s: float = 4.0
) -> Iterator[LivePipeline]:
    """Start everything (database and logs under ``cache`` named ``name``), the detectors
    starting their replay ``lead_s`` seconds from now; stop every process on exit."""
    from vtwin.services.up import (
        ProcessGroup,
        UpOptions,
        child_env,
        start_detectors,
        start_services,
    )

    suite = bench_suite(cache)
    info = json.loads((suite / "manifest.json").read_text())["scenarios"][0]
    site_file = suite / "site.yaml"
    site = SiteConfig.load(site_file)
    db = cache / f"{name}.sqlite"
    for f in (db, Path(f"{db}-wal"), Path(f"{db}-shm")):
        f.unlink(missing_ok=True)
    logs = cache / f"{name}-logs"
    opts = UpOptions(site=site_file, listen=listen, db=db, loop=loop, log_dir=logs)
    group = ProcessGroup(child_env(listen), opts.log_dir)
    store = StatusStore(site.site)
    pairs = [(c.id, str(suite / info["id"] / f"{c.id}.mp4")) for c in site.cameras]
    try:
        start_services(group, opts)
        with open_session(ZenohOptions("client", (listen,))) as session:
            session.declare_subscriber(store.keyexpr, store.on_status)
            wait_for_services(session, Keys(site.site), ("tracker", "collision", "logger"))
            start_detectors(group, opts, pairs, time.time() + lead_s)
            yield LivePipeline(group, store, site, info, len(pairs))
    finally:
        group.stop_all()
