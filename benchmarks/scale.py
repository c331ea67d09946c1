"""``vtwin bench scale``: how far one tracker and collision service go, several sites on one
bus, and the pipeline over two hosts, with replayed detections (no inference).

Detections are the bench scenario's truth boxes with 2 px of noise (the ``--seconds`` up to
just after its crash: all of it by default), sent as real detectors send them: one
``DetectionsMessage`` per camera and frame on ``vtwin/<site>/cam/<cam>/detections`` at 20 Hz
in real time, each camera with its detector liveliness token. Past the
scenario's four cameras, camera ``k`` is a copy of camera ``(k - 1) % 4 + 1`` (same pose, its
own noise), so a vehicle is seen by ``N / 4`` views that fusion must merge: the tracker does
the work of N cameras.

- ``cameras``: N = 4, 8, 16, 32, 64 into one router, tracker, collision service and logger.
  Per N: whether it keeps up (every tick made, none late, no detections dropped, tracker tick
  p99 within the 50 ms period), tracker and collision tick p50/p99, capture-to-publish
  latency, each one's CPU (share of one core).
- ``sites``: S sites of 4 cameras on one router, each its own tracker and collision service,
  one logger for all: collision messages published (the collision services' counts) against
  stored (the logger's file), and duplicates.
- ``hosts``: two network namespaces joined by a veth pair, a router in each, meshed: the
  detections' host (router A and the replayer) and the services' host (router B, tracker,
  collision, logger). The link is cut and restored mid-run; collision messages published
  against stored, and the frames that could not cross while it was down (live data: not
  replayed). Needs root and iproute2.

Linux only (/proc for CPU).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
import zenoh

from vtwin.benchmarks import add_json_argument, print_result
from vtwin.benchmarks.live import bench_suite, cpu_seconds
from vtwin.benchmarks.netns import NamespaceUnavailable, veth_namespace
from vtwin.common.detection import TWIN_CLASSES
from vtwin.common.messages import DetectionsMessage, encode
from vtwin.common.site import SiteConfig
from vtwin.services.bus import Keys, ZenohOptions, instance_id, open_session, wait_for_services
from vtwin.services.watch import StatusStore

__all__ = ["add_parser", "measure_cameras", "measure_hosts", "measure_sites", "run"]

CAMERAS = (4, 8, 16, 32, 64)
SITES = 8
SECONDS = 12.0
TICK_P99_MS = 50.0  # a 20 Hz tick's period
NOISE_PX = 2.0


def scaled_site(suite: Path, out: Path, cameras: int, name: str) -> Path:
    """The bench suite's site with ``cameras`` cameras (copies of its own past its count),
    named ``name``, its path map referenced where it is; returns the site file."""
    doc = yaml.safe_load((suite / "site.yaml").read_text())
    base = doc["cameras"]
    cams = []
    for k in range(cameras):
        cam = dict(base[k % len(base)])
        cam["id"] = f"cam{k + 1}"
        cam["source"] = f"{cam['id']}.mp4"
        cams.append(cam)
    doc.update(site=name, cameras=cams, paths=str((suite / "paths.json").resolve()))
    out.mkdir(parents=True, exist_ok=True)
    file = out / f"{name}.yaml"
    file.write_text(yaml.safe_dump(doc, sort_keys=False))
    return file


@dataclass
class Replay:
    """Every camera's detections messages of a scenario, encoded ahead, for one site."""

    site: str
    cams: list[str]
    payloads: list[list[bytes]]  # [frame][camera]
    fps: float


def make_replay(
    suite: Path, site_file: Path, start_at: float, seed: int = 0, seconds: float = SECONDS
) -> Replay:
    from vtwin.twin.truth import MIN_VISIBLE, ScenarioTruth

    site = SiteConfig.load(site_file)
    info = json.loads((suite / "manifest.json").read_text())["scenarios"][0]
    truth = ScenarioTruth.load(suite / info["id"] / "truth.msgpack")
    base = len(yaml.safe_load((suite / "site.yaml").read_text())["cameras"])
    rng = np.random.default_rng(seed)
    n = min(len(truth.frame_times), int(round(seconds * truth.fps)))
    # The ``seconds`` up to just after the scenario's meeting (a short run still carries the
    # warnings a collision service publishes); the whole scenario when it is that long.
    cols = info.get("collisions") or []
    meet = cols[0]["t"] if cols else info.get("conflict", {}).get("planned_meeting_t", 0.0)
    first = int(np.clip(round((float(meet) + 0.5) * truth.fps) - n, 0, len(truth.frame_times) - n))
    # Each box of its vehicle's class, named as the committed detector names them.
    cls_of = np.array([v.cls for v in truth.vehicles], dtype=np.float64)
    names = dict(enumerate(TWIN_CLASSES))
    payloads = []
    for j in range(n):
        k = first + j
        row = []
        for ci, cam in enumerate(site.cameras):
            vidx, b = truth.boxes(k, ci % base)
            keep = b[:, 4] >= MIN_VISIBLE
            vidx, b = vidx[keep], b[keep]
            xy = b[:, :4] + rng.normal(0.0, NOISE_PX, (len(b), 4))
            xy[:, [0, 2]] = np.sort(xy[:, [0, 2]], axis=1)  # noise must not turn a box inside out
            xy[:, [1, 3]] = np.sort(xy[:, [1, 3]], axis=1)
            boxes = np.column_stack([xy, np.full(len(b), 0.9), cls_of[vidx]])
            w, h = cam.image_size
            t = start_at + j / truth.fps
            msg = DetectionsMessage(cam.id, j, t, (w, h), boxes, classes=names)
            row.append(encode(msg))
        payloads.append(row)
    return Replay(site.site, [c.id for c in site.cameras], payloads, float(truth.fps))


def send(session: zenoh.Session, replays: Sequence[Replay], start_at: float) -> int:
    """Publish the replays in real time, every camera of every site at each frame time (with
    its liveliness token, as a detector has); returns the messages sent."""
    inst = instance_id()
    pubs: list[list[zenoh.Publisher]] = []
    tokens: list[zenoh.LivelinessToken] = []
    for r in replays:
        keys = Keys(r.site)
        pubs.append([session.declare_publisher(keys.detections(c)) for c in r.cams])
        tokens += [
            session.liveliness().declare_token(keys.alive("detector", f"{c}/{inst}"))
            for c in r.cams
        ]
    sent = 0
    try:
        n = min(len(r.payloads) for r in replays)
        fps = replays[0].fps
        for k in range(n):
            wait = start_at + k / fps - time.time()
            if wait > 0:
                time.sleep(wait)
            for r, ps in zip(replays, pubs, strict=True):
                for pub, payload in zip(ps, r.payloads[k], strict=True):
                    pub.put(payload)
                    sent += 1
    finally:
        for ps in pubs:
            for p in ps:
                p.undeclare()
        for t in tokens:
            t.undeclare()
    return sent


@contextlib.contextmanager
def _services(
    listen: str, sites: Sequence[Path], db: Path, logs: Path, router: bool = True
) -> Iterator[Any]:
    from vtwin.services.router import wait_for_endpoint
    from vtwin.services.up import ProcessGroup, child_env

    group = ProcessGroup(child_env(listen), logs)
    try:
        if router:
            group.start("router", ["router", "--listen", listen])
            if not wait_for_endpoint(listen, 15.0):
                raise RuntimeError(f"the bench's router did not listen on {listen}")
        group.start("logger", ["logger", "--db", str(db), "--site", str(sites[0])])
        for k, s in enumerate(sites):
            group.start(f"collision-{k}", ["collision", "--site", str(s)], "collision")
            group.start(f"tracker-{k}", ["tracker", "--site", str(s)], "tracker")
        yield group
    finally:
        group.stop_all()


def _stored(db: Path) -> tuple[int, int]:
    """Rows in the logger's file, and distinct (site, zone, t, pair) among them."""
    with sqlite3.connect(db) as con:
        rows = con.execute("SELECT site, zone, t, a, b FROM collision").fetchall()
    return len(rows), len(set(rows))


def _run_sites(
    listen: str,
    suite: Path,
    work: Path,
    site_files: list[Path],
    seconds: float,
    connect: str | None = None,
    during: Any = None,
) -> dict[str, Any]:
    """Start the services for ``site_files``, replay every site at once, and collect each
    service's last status and CPU over the replay."""
    names = [SiteConfig.load(f).site for f in site_files]
    db = work / "log.sqlite"
    stores = {n: StatusStore(n) for n in names}
    with _services(listen, site_files, db, work / "logs", router=connect is None) as group:
        opts = ZenohOptions("client", (connect or listen,))
        with open_session(ZenohOptions("client", (listen,))) as watch:
            for s in stores.values():
                watch.declare_subscriber(s.keyexpr, s.on_status)
            for k, n in enumerate(names):  # one logger for all, its token under the first
                wanted = ("tracker", "collision", "logger") if k == 0 else ("tracker", "collision")
                wait_for_services(watch, Keys(n), wanted, 60.0)
            start_at = time.time() + 3.0
            replays = [
                make_replay(suite, f, start_at, seed=k, seconds=seconds)
                for k, f in enumerate(site_files)
            ]
            pids = {c.name: c.proc.pid for c in group.running()}
            with open_session(opts) as session:
                box: dict[str, Any] = {}
                th = threading.Thread(
                    target=lambda: box.update(sent=send(session, replays, start_at)), daemon=True
                )
                th.start()
                time.sleep(max(0.0, start_at + 0.5 - time.time()))
                cpu0, t0 = {n: cpu_seconds(p) for n, p in pids.items()}, time.perf_counter()
                extra = during(start_at) if during is not None else None
                th.join()
                wall = time.perf_counter() - t0
                cpu = {n: (cpu_seconds(p) - cpu0[n]) / wall for n, p in pids.items()}
            drained = _drain(list(stores.values()))
    stored, distinct = _stored(db)
    per_site = {}
    for n in names:
        latest = stores[n].statuses()
        trk = next((s for s in latest if s.service == "tracker"), None)
        col = next((s for s in latest if s.service == "collision"), None)
        per_site[n] = {"tracker": trk.counts if trk else {}, "collision": col.counts if col else {}}
    return {
        "sent": box.get("sent", 0),
        "frames": len(replays[0].payloads),
        "per_site": per_site,
        "cpu_cores": {k: round(v, 3) for k, v in sorted(cpu.items())},
        "stored": stored,
        "stored_distinct": distinct,
        "published": sum(s["collision"].get("published", 0) for s in per_site.values()),
        "drain_s": drained,
        "extra": extra,
    }


def _drain(stores: Sequence[StatusStore], quiet_s: float = 2.5, limit_s: float = 120.0) -> float:
    """Wait until every tracker and collision service has worked off what it was sent (their
    tick counts unchanged for ``quiet_s``, nothing queued) and reported it; returns about how
    long after the call the last tick was made (0: they kept up)."""
    t0 = time.time()

    def state() -> tuple[tuple[str, int, int], ...]:
        return tuple(
            (f"{st.site}/{s.service}", s.counts.get("ticks", 0), s.counts.get("queued", 0))
            for st in stores
            for s in st.statuses()
            if s.service in ("tracker", "collision")
        )

    last, since = state(), time.time()
    while time.time() - t0 < limit_s:
        time.sleep(0.5)
        now = state()
        if now != last:
            last, since = now, time.time()
        elif time.time() - since >= quiet_s and all(q == 0 for _, _, q in now):
            break
    time.sleep(1.5)  # the logger's batch writer
    return round(max(0.0, since - t0 - 1.0), 1)  # a status comes once a second


def _keeps_up(trk: dict[str, int], frames: int) -> bool:
    return (
        trk.get("ticks", 0) >= frames - 2
        and trk.get("late", 0) == 0
        and trk.get("dropped", 0) == 0
        and trk.get("tick_us_p99", 10**9) <= TICK_P99_MS * 1000
    )


def measure_cameras(
    counts: Sequence[int] = CAMERAS,
    listen: str = "tcp/127.0.0.1:7462",
    cache: Path | None = None,
    seconds: float = SECONDS,
) -> dict[str, Any]:
    suite = bench_suite(cache or Path.home() / ".cache" / "vtwin")
    out: dict[str, Any] = {}
    for n in counts:
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            site = scaled_site(suite, work, n, "scale")
            r = _run_sites(listen, suite, work, [site], seconds)
        s = r["per_site"]["scale"]
        trk, col = s["tracker"], s["collision"]
        out[str(n)] = {
            "keeps_up": _keeps_up(trk, r["frames"]),
            "tick_ms_p50": round(trk.get("tick_us_p50", 0) / 1000, 2),
            "tick_ms_p99": round(trk.get("tick_us_p99", 0) / 1000, 2),
            "collision_tick_ms_p50": round(col.get("tick_us_p50", 0) / 1000, 2),
            "collision_tick_ms_p99": round(col.get("tick_us_p99", 0) / 1000, 2),
            "latency_ms_p50": round(col.get("latency_us_p50", 0) / 1000, 1),
            "latency_ms_p99": round(col.get("latency_us_p99", 0) / 1000, 1),
            "ticks": trk.get("ticks", 0),
            "frames": r["frames"],
            "late": trk.get("late", 0),
            "dropped": trk.get("dropped", 0),
            "messages_per_s": round(r["sent"] / seconds, 1),
            "tracker_cpu": r["cpu_cores"].get("tracker-0", 0.0),
            "collision_cpu": r["cpu_cores"].get("collision-0", 0.0),
            "router_cpu": r["cpu_cores"].get("router", 0.0),
        }
    return out


def measure_sites(
    sites: int = SITES,
    listen: str = "tcp/127.0.0.1:7463",
    cache: Path | None = None,
    seconds: float = SECONDS,
) -> dict[str, Any]:
    suite = bench_suite(cache or Path.home() / ".cache" / "vtwin")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        files = [scaled_site(suite, work, 4, f"site{k + 1}") for k in range(sites)]
        r = _run_sites(listen, suite, work, files, seconds)
    per = r["per_site"]
    return {
        "sites": sites,
        "cameras_per_site": 4,
        "keeps_up": all(_keeps_up(s["tracker"], r["frames"]) for s in per.values()),
        "published": r["published"],
        "stored": r["stored"],
        "duplicates": r["stored"] - r["stored_distinct"],
        "every_message_stored_once": r["published"] == r["stored"] == r["stored_distinct"],
        # How long after the replay's end the slowest site had worked off its backlog.
        "behind_at_end_s": r["drain_s"],
        "tick_ms_p99_max": round(
            max(s["tracker"].get("tick_us_p99", 0) for s in per.values()) / 1000, 2
        ),
        "late_max": max(s["tracker"].get("late", 0) for s in per.values()),
        "cpu_cores_total": round(sum(r["cpu_cores"].values()), 3),
        "cpu_cores": r["cpu_cores"],
    }


def measure_hosts(
    cut_s: float | None = None,
    cache: Path | None = None,
    seconds: float = SECONDS,
    port: int = 7464,
) -> dict[str, Any]:
    """Detections' host A (a namespace: its router, the replayer) and the services' host B
    (this namespace: router, tracker, collision, logger); the routers meshed over the veth;
    the link cut for ``cut_s`` seconds mid-run."""
    from vtwin.services.router import wait_for_endpoint
    from vtwin.services.up import child_env

    suite = bench_suite(cache or Path.home() / ".cache" / "vtwin")
    cut_s = min(2.0, seconds / 4) if cut_s is None else cut_s
    with (
        veth_namespace("vtscale", 232) as (ns, host_if, host_ip, ns_ip),
        tempfile.TemporaryDirectory() as tmp,
    ):
        work = Path(tmp)
        site = scaled_site(suite, work, 4, "hosts")
        b_listen = f"tcp/127.0.0.1:{port},tcp/{host_ip}:{port}"
        a_endpoint = f"tcp/{ns_ip}:{port}"
        logs = work / "logs"
        logs.mkdir()
        router_b = subprocess.Popen(
            [sys.executable, "-m", "vtwin.cli", "router", "--listen", b_listen],
            env=child_env(f"tcp/127.0.0.1:{port}"),
            stdout=open(logs / "router-b.log", "wb"),  # noqa: SIM115 - the child keeps it
            stderr=subprocess.STDOUT,
        )
        # Router A, in the namespace, connects to B: the two are one Zenoh network.
        router_a = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, "-m", "vtwin.cli", "router",
             "--listen", a_endpoint, "--connect", f"tcp/{host_ip}:{port}"],
            env=child_env(a_endpoint),
            stdout=open(logs / "router-a.log", "wb"),  # noqa: SIM115 - the child keeps it
            stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            if not wait_for_endpoint(f"tcp/127.0.0.1:{port}", 15.0):
                raise RuntimeError("router B did not listen")
            cut: dict[str, float] = {}

            def during(start_at: float) -> dict[str, float]:
                time.sleep(max(0.0, start_at + seconds / 3 - time.time()))
                cut["at"] = time.time() - start_at
                subprocess.run(["ip", "link", "set", host_if, "down"], check=True)
                time.sleep(cut_s)
                subprocess.run(["ip", "link", "set", host_if, "up"], check=True)
                cut["restored_at"] = time.time() - start_at
                return cut

            r = _run_replay_from_namespace(
                ns, a_endpoint, f"tcp/127.0.0.1:{port}", suite, work, site, seconds, during
            )
        finally:
            for p in (router_a, router_b):
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    s = r["per_site"]["hosts"]
    return {
        "link_cut_s": [round(cut.get("at", 0), 2), round(cut.get("restored_at", 0), 2)],
        "published": r["published"],
        "stored": r["stored"],
        "duplicates": r["stored"] - r["stored_distinct"],
        "nothing_lost": r["published"] == r["stored"] == r["stored_distinct"],
        "detections_sent": r["sent"],
        "detections_received": s["tracker"].get("received", 0),
        "ticks": s["tracker"].get("ticks", 0),
        "frames": r["frames"],
    }


def _run_replay_from_namespace(
    ns: str,
    a_endpoint: str,
    b_local: str,
    suite: Path,
    work: Path,
    site: Path,
    seconds: float,
    during: Any,
) -> dict[str, Any]:
    """The services on B (this namespace), the replayer as a process on A (the namespace)."""
    name = SiteConfig.load(site).site
    db = work / "log.sqlite"
    store = StatusStore(name)
    with _services(b_local, [site], db, work / "logs", router=False):
        with open_session(ZenohOptions("client", (b_local,))) as watch:
            watch.declare_subscriber(store.keyexpr, store.on_status)
            wait_for_services(watch, Keys(name), ("tracker", "collision", "logger"), 60.0)
            start_at = time.time() + 4.0
            box: dict[str, Any] = {}

            def replay() -> None:
                p = subprocess.run(
                    ["ip", "netns", "exec", ns, sys.executable, "-m", "vtwin.benchmarks.scale",
                     "--replay", str(suite), str(site), f"{start_at:.3f}", a_endpoint,
                     str(seconds)],
                    capture_output=True, text=True, timeout=seconds + 60,
                )  # fmt: skip
                box["out"], box["err"] = p.stdout, p.stderr

            th = threading.Thread(target=replay, daemon=True)
            th.start()
            extra = during(start_at) if during is not None else None
            th.join()
            _drain([store])
    stored, distinct = _stored(db)
    latest = store.statuses()
    trk = next((s for s in latest if s.service == "tracker"), None)
    col = next((s for s in latest if s.service == "collision"), None)
    try:
        sent = int(json.loads(box.get("out") or "{}").get("sent", 0))
    except ValueError:
        sent = 0
    if not sent:
        raise RuntimeError(f"the replayer on host A failed: {box.get('err', '')[-800:]}")
    return {
        "sent": sent,
        "frames": int(round(seconds * 20)),  # the bench scenario runs at 20 fps
        "per_site": {
            name: {"tracker": trk.counts if trk else {}, "collision": col.counts if col else {}}
        },
        "stored": stored,
        "stored_distinct": distinct,
        "published": col.counts.get("published", 0) if col else 0,
        "extra": extra,
    }


def _replay_main(argv: Sequence[str]) -> int:
    """``python -m vtwin.benchmarks.scale --replay SUITE SITE START ENDPOINT SECONDS``: the
    hosts case's replayer, run inside the detections' namespace."""
    suite, site, start, endpoint, seconds = argv
    replay = make_replay(Path(suite), Path(site), float(start), seconds=float(seconds))
    with open_session(ZenohOptions("client", (endpoint,))) as session:
        sent = send(session, [replay], float(start))
    print(json.dumps({"sent": sent}))
    return 0


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "scale",
        help="replayed detections: cameras into one tracker (4..64), sites on one bus, two hosts",
    )
    add_json_argument(p)
    p.add_argument(
        "--cameras",
        default=",".join(str(c) for c in CAMERAS),
        help="camera counts into one tracker and collision service ('' to skip)",
    )
    p.add_argument("--sites", type=int, default=SITES, help="sites of 4 cameras (0 to skip)")
    p.add_argument(
        "--hosts", action=argparse.BooleanOptionalAction, default=True,
        help="the two-host case (root and iproute2; skipped with a reason otherwise)",
    )  # fmt: skip
    p.add_argument("--seconds", type=float, default=SECONDS, help="replayed seconds per case")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    counts = [int(c) for c in str(args.cameras).split(",") if c.strip()]
    result: dict[str, Any] = {"seconds": args.seconds, "cores": os.cpu_count()}
    result["cameras"] = measure_cameras(counts, seconds=args.seconds) if counts else {}
    result["sites"] = measure_sites(args.sites, seconds=args.seconds) if args.sites else {}
    if args.hosts:
        try:
            result["hosts"] = measure_hosts(seconds=args.seconds)
        except NamespaceUnavailable as e:
            result["hosts"] = {"skipped": str(e)}
    print_result(result, args.json)
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--replay":
        raise SystemExit(_replay_main(sys.argv[2:]))
    raise SystemExit("run it as `vtwin bench scale`")
