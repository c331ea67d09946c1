"""The ``vtwin`` command."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["build_parser", "main"]

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "vtwin-detector.onnx"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="vtwin",
        description="Multi-camera vehicle tracking and collision prediction over a digital twin.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    demo = sub.add_parser(
        "demo",
        help="the distributed pipeline on a collision and a safe scenario; videos and PNGs",
        description="Build path maps, run a collision and a safe near-miss scenario through "
        "tracking, prediction and collision assessment, and write annotated videos, PNGs and "
        "summary.json.",
    )
    demo.add_argument("--out", type=Path, default=Path("vtwin-demo"), help="output folder")
    demo.add_argument("--seed", type=int, default=7, help="random seed")
    demo.add_argument("--quiet", action="store_true", help="no progress bars or live warnings")
    demo.add_argument(
        "--listen",
        default="tcp/127.0.0.1:7447",
        help="the router's endpoint (clients connect here)",
    )
    demo.add_argument("--model", type=Path, default=None, help="ONNX detector (default: ours)")

    twin = sub.add_parser("twin", help="the SUMO digital twin: scenario suites and previews")
    twin_sub = twin.add_subparsers(dest="twin", metavar="TWIN", required=True)
    suite = twin_sub.add_parser(
        "suite",
        help="generate a site and K scenarios with videos and ground truth",
        description="Write DIR/site.yaml, DIR/manifest.json and per scenario DIR/<id>/cam<k>.mp4 "
        "and DIR/<id>/truth.msgpack. Same seed, same manifest and truth, byte for byte.",
    )
    suite.add_argument("--out", type=Path, required=True, help="output folder DIR")
    suite.add_argument(
        "--net", type=Path, default=None, help="any SUMO .net.xml (default: our four-zone town)"
    )
    suite.add_argument("--cameras", type=int, default=4, help="number of cameras")
    suite.add_argument("--scenarios", type=int, default=10, help="number of scenarios K")
    suite.add_argument("--seed", type=int, default=0, help="random seed")
    suite.add_argument("--duration", type=float, default=15.0, help="seconds per scenario")
    suite.add_argument("--fps", type=float, default=20.0, help="frames per second")
    suite.add_argument(
        "--collision-share",
        type=float,
        default=0.5,
        help="share of collision scenarios (the rest are near misses)",
    )
    suite.add_argument("--no-video", action="store_true", help="ground truth only, no videos")
    suite.add_argument("--size", default="1280x720", help="image size WxH (e.g. 2048x2048)")
    suite.add_argument("--workers", type=int, default=1, help="parallel processes")
    suite.add_argument(
        "--cameras-file",
        type=Path,
        default=None,
        help="a site YAML whose cameras (intrinsics + pose) to use instead of automatic placement",
    )
    tnet = twin_sub.add_parser(
        "net", help="a SUMO network from netgenerate (grid, spider or rand) for --net"
    )
    tnet.add_argument("--kind", choices=("grid", "spider", "rand"), default="rand")
    tnet.add_argument("--seed", type=int, default=0, help="netgenerate's random seed")
    tnet.add_argument("--out", type=Path, required=True, help=".net.xml file to write")
    prev = twin_sub.add_parser("preview", help="a PNG mosaic of all cameras at one frame")
    prev.add_argument("dir", type=Path, help="suite folder")
    prev.add_argument("--scenario", default=None, help="scenario id (default: first collision)")
    prev.add_argument("--frame", type=int, default=None, help="frame index (default: contact)")
    prev.add_argument("--out", type=Path, required=True, help="PNG file to write")

    paths = sub.add_parser("paths", help="path maps (Alg. 1)")
    paths_sub = paths.add_subparsers(dest="paths", metavar="PATHS", required=True)
    pbuild = paths_sub.add_parser(
        "build", help="drive every route alone, observe it through the cameras, fuse path maps"
    )
    pbuild.add_argument("--site", type=Path, required=True, help="DIR/site.yaml of a twin suite")
    pbuild.add_argument("--out", type=Path, required=True, help="paths file to write")
    pbuild.add_argument(
        "--from",
        dest="source",
        choices=("truth", "video"),
        default="truth",
        help="ground-truth boxes with noise, or the detector on rendered video",
    )
    pbuild.add_argument("--traversals", type=int, default=5, help="drives per route")
    pbuild.add_argument(
        "--model", type=Path, default=None, help="--from video: ONNX detector (default: ours)"
    )
    pbuild.add_argument(
        "--every", type=int, default=2, help="--from video: detect every n-th frame"
    )
    pbuild.add_argument("--noise-px", type=float, default=2.0, help="box noise (truth), pixels")
    pbuild.add_argument("--seed", type=int, default=0, help="random seed")

    ev = sub.add_parser(
        "eval",
        help="run the pipeline's code over a twin suite and score it against ground truth",
        description="Collision detection rate, false alarms, lead time and tracking quality "
        "(MOTA, IDF1, HOTA in world coordinates) over every scenario of a suite.",
    )
    ev.add_argument("dir", type=Path, help="suite folder (vtwin twin suite --out DIR)")
    ev.add_argument(
        "--from",
        dest="source",
        choices=("truth", "video"),
        default="truth",
        help="noised ground-truth boxes, or the detector on the suite's videos",
    )
    ev.add_argument(
        "--model", type=Path, default=None, help="--from video: ONNX detector (default: ours)"
    )
    ev.add_argument(
        "--paths",
        type=Path,
        default=None,
        help="paths file (default DIR/paths.json, built from truth if missing)",
    )
    ev.add_argument("--noise-px", type=float, default=2.0, help="box noise (truth), pixels")
    ev.add_argument(
        "--alarm-p",
        type=float,
        default=None,
        help="alarm threshold (default: the site's thresholds.alarm_p)",
    )
    ev.add_argument(
        "--method",
        default="ours",
        help="comma-separated methods, run on the same observations: ours, paper (Alg. 2-5 as "
        "written), ttc (constant-velocity TTC < 3 s on our tracks), norfair, bytetrack, ocsort "
        "(those trackers feeding our prediction and collision stages), or 'all'; the first is "
        "the headline, the rest go to 'compare'",
    )
    ev.add_argument(
        "--workers", type=int, default=1, help="scenarios run in this many processes at once"
    )
    ev.add_argument(
        "--det-cache",
        type=Path,
        default=None,
        help="--from video: keep the detector's output here per scenario, model and video, and "
        "read it back on the next run (compare trackers or thresholds without re-detecting)",
    )
    ev.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write a report here: REPORT.md, plots, worst-case annotated videos",
    )
    ev.add_argument(
        "--scenarios",
        type=int,
        default=None,
        help="only the first N scenarios (the paper's method is slow)",
    )
    ev.add_argument("--json", action="store_true", help="print only the JSON object")

    bench = sub.add_parser("bench", help="benchmarks that print JSON")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
    core = bench_sub.add_parser(
        "core",
        help="K-D tree vs linear search; tick cost at 10/50/200 vehicles vs the paper's algorithms",
    )
    core.add_argument("--json", action="store_true", help="print only the JSON object")
    core.add_argument("--quick", action="store_true", help="fewer repetitions (for tests)")
    rbench = bench_sub.add_parser("render", help="virtual camera frames per second on one core")
    rbench.add_argument("--json", action="store_true", help="print only the JSON object")
    rbench.add_argument("--size", default="1280x720", help="image size WxH")
    rbench.add_argument("--vehicles", type=int, default=30, help="vehicles placed in view")
    rbench.add_argument("--frames", type=int, default=100, help="frames to time")
    dbench = bench_sub.add_parser(
        "detector",
        help="our detector vs a YOLO11n-shaped network on one onnxruntime thread; held-out mAP",
    )
    dbench.add_argument("--json", action="store_true", help="print only the JSON object")
    dbench.add_argument("--model", type=Path, default=None, help="ONNX model (default: ours)")
    dbench.add_argument("--frames", type=int, default=100, help="frames to time per model")
    dbench.add_argument(
        "--quick", action="store_true", help="a small held-out set and fewer frames (for tests)"
    )

    _service_parsers(sub)

    pbench = bench_sub.add_parser(
        "pipeline",
        help="a 4-camera scenario at 20 fps in real time through the distributed pipeline",
    )
    pbench.add_argument("--json", action="store_true", help="print only the JSON object")
    pbench.add_argument("--listen", default="tcp/127.0.0.1:7460", help="the bench's router")
    sbench = bench_sub.add_parser(
        "soak",
        help="the pipeline on looping 4-camera videos for minutes: memory growth and queues",
    )
    sbench.add_argument("--json", action="store_true", help="print only the JSON object")
    sbench.add_argument("--duration", type=float, default=300.0, help="seconds measured")
    sbench.add_argument("--warmup", type=float, default=20.0, help="seconds before the first RSS")
    sbench.add_argument("--listen", default="tcp/127.0.0.1:7461", help="the bench's router")

    train = sub.add_parser("train", help="train models (needs the 'train' extra: torch, onnx)")
    train_sub = train.add_subparsers(dest="train", metavar="MODEL", required=True)
    tdet = train_sub.add_parser(
        "detector",
        help="render twin data, train the vehicle detector, export ONNX and its model card",
    )
    tdet.add_argument("--out", type=Path, default=DEFAULT_MODEL, help="ONNX file to write")
    tdet.add_argument("--steps", type=int, default=3500, help="training steps of 16 images")
    tdet.add_argument("--seed", type=int, default=0, help="random seed")
    tdet.add_argument("--workers", type=int, default=2, help="render processes")
    tdet.add_argument(
        "--cache", type=Path, default=None, help="rendered data cache (~/.cache/vtwin/detector)"
    )
    return parser


def _site_arg(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument(
        "--site",
        type=Path,
        default=os.environ.get("VTWIN_SITE") or None,
        required=required and not os.environ.get("VTWIN_SITE"),
        help="site.yaml ($VTWIN_SITE)",
    )


def _service_parsers(sub: Any) -> None:
    from services.bus import DEFAULT_ROUTER, add_zenoh_arguments

    r = sub.add_parser("router", help="a Zenoh router for the services to connect to")
    add_zenoh_arguments(r)

    d = sub.add_parser("detector", help="one camera: frames -> detections on the bus")
    _site_arg(d)
    d.add_argument(
        "--camera",
        default=os.environ.get("VTWIN_CAMERA", "auto"),
        help="camera id of the site, or 'auto' to claim a free one ($VTWIN_CAMERA)",
    )
    d.add_argument(
        "--source",
        default=os.environ.get("VTWIN_SOURCE") or None,
        help="video file, RTSP URL or device number; '{camera}' is replaced by the camera id "
        "($VTWIN_SOURCE; default: the camera's source in the site file)",
    )
    d.add_argument(
        "--model",
        type=Path,
        default=os.environ.get("VTWIN_MODEL") or None,
        help="ONNX detect model, ours or a YOLO11/YOLOv8 export ($VTWIN_MODEL; default ours)",
    )
    d.add_argument(
        "--as-fast-as-possible",
        action="store_true",
        help="replay files without real-time pacing and without dropping frames",
    )
    d.add_argument("--start-at", type=float, default=None, help="epoch time of frame 0 (files)")
    d.add_argument("--fps", type=float, default=None, help="override the source's frame rate")
    d.add_argument(
        "--replay-speed",
        type=float,
        default=1.0,
        help="files: play at this multiple of real time (capture times stay the video's)",
    )
    d.add_argument(
        "--loop", action="store_true", help="files: start again at the end (soak runs, kiosks)"
    )
    d.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    d.add_argument("--score", type=float, default=0.35, help="detection score threshold")
    d.add_argument("--queue", type=int, default=2, help="frames buffered before the oldest drop")
    add_zenoh_arguments(d)

    t = sub.add_parser("tracker", help="fuse all cameras, track, associate, predict")
    _site_arg(t)
    t.add_argument("--paths", type=Path, default=None, help="path map (default: the site's)")
    t.add_argument(
        "--tick-s",
        type=float,
        default=0.05,
        help="tick length, seconds: one frame per camera per tick (0.05 suits 20 fps cameras)",
    )
    t.add_argument(
        "--max-wait-ms", type=float, default=100.0, help="longest wait for a slow camera"
    )
    t.add_argument(
        "--stall-s",
        type=float,
        default=1.0,
        help="stop waiting for a camera whose frames stopped this long ago (status: stalled)",
    )
    add_zenoh_arguments(t)

    c = sub.add_parser("collision", help="collision probabilities from tracks")
    _site_arg(c)
    add_zenoh_arguments(c)

    lg = sub.add_parser("logger", help="store collision messages in SQLite; serve history")
    lg.add_argument(
        "--db",
        type=Path,
        default=Path(os.environ.get("VTWIN_DB", "vtwin-collisions.sqlite")),
        help="SQLite file ($VTWIN_DB)",
    )
    _site_arg(lg, required=False)
    add_zenoh_arguments(lg)

    up = sub.add_parser("up", help="start router, detectors, tracker, collision and logger")
    _site_arg(up)
    up.add_argument(
        "--sources",
        nargs="+",
        required=True,
        help="one source per camera, or a folder of <camera>.mp4 files",
    )
    up.add_argument("--cameras", type=int, default=None, help="use the first N cameras")
    up.add_argument("--listen", default=DEFAULT_ROUTER, help="router endpoint")
    up.add_argument("--db", type=Path, default=Path("vtwin-collisions.sqlite"))
    up.add_argument("--model", type=Path, default=None, help="ONNX detect model")
    up.add_argument("--as-fast-as-possible", action="store_true", help="replay files unpaced")
    up.add_argument("--replay-speed", type=float, default=1.0, help="files: multiple of real time")
    up.add_argument("--exit-when-done", action="store_true", help="stop when every source ends")
    up.add_argument("--log-dir", type=Path, default=None, help="one log file per service")
    up.add_argument("--quiet", action="store_true", help="no status lines")
    up.add_argument(
        "--start-delay",
        type=float,
        default=4.0,
        help="seconds from start to frame 0 of file sources (detectors load their model)",
    )

    w = sub.add_parser("watch", help="print collision messages as they come")
    w.add_argument("keyexpr", nargs="?", default="vtwin/**/collision")
    w.add_argument("--limit", type=int, default=0, help="stop after N messages")
    add_zenoh_arguments(w)

    h = sub.add_parser("history", help="query the logger's stored collision messages")
    h.add_argument("--site-name", default="twin", help="site name (the 'name' in site.yaml)")
    h.add_argument("--since", type=float, default=None, help="from this capture time (epoch s)")
    h.add_argument("--until", type=float, default=None, help="up to this capture time")
    h.add_argument("--pair", default=None, help="only this pair of track ids, A,B")
    h.add_argument("--limit", type=int, default=None, help="at most N rows")
    h.add_argument("--json", action="store_true", help="print one JSON object per row")
    add_zenoh_arguments(h)


def _services(args: argparse.Namespace) -> int:
    from services.bus import StopFlag, ZenohOptions

    cmd = args.command
    stop = StopFlag().install()
    if cmd == "router":
        from services.router import run_router

        return run_router(ZenohOptions.from_args(args, mode="router"), stop)
    if cmd in ("up",):
        from services.up import UpOptions, run_up

        return run_up(
            UpOptions(
                site=args.site,
                sources=tuple(args.sources),
                cameras=args.cameras,
                listen=args.listen,
                db=args.db,
                model=args.model,
                realtime=not args.as_fast_as_possible,
                replay_speed=args.replay_speed,
                exit_when_done=args.exit_when_done,
                log_dir=args.log_dir,
                quiet=args.quiet,
                start_delay_s=args.start_delay,
            ),
            stop,
        )
    zopts = ZenohOptions.from_args(args)
    if cmd == "detector":
        from services.detector import DetectorOptions, default_model, run_detector

        return run_detector(
            DetectorOptions(
                site=args.site,
                camera=args.camera,
                source=args.source,
                model=args.model or default_model(),
                zenoh=zopts,
                realtime=not args.as_fast_as_possible,
                replay_speed=args.replay_speed,
                loop=args.loop,
                start_at=args.start_at,
                fps=args.fps,
                threads=args.threads,
                score=args.score,
                queue=args.queue,
            ),
            stop,
        )
    if cmd == "tracker":
        from services.tracker import TrackerOptions, run_tracker

        return run_tracker(
            TrackerOptions(
                site=args.site,
                zenoh=zopts,
                paths=args.paths,
                tick_s=args.tick_s,
                max_wait_s=args.max_wait_ms / 1000.0,
                stall_s=args.stall_s,
            ),
            stop,
        )
    if cmd == "collision":
        from services.collision import CollisionOptions, run_collision

        return run_collision(CollisionOptions(site=args.site, zenoh=zopts), stop)
    if cmd == "logger":
        from common.site import SiteConfig
        from services.logger import LoggerOptions, run_logger

        name = SiteConfig.load(args.site).site if args.site else "_all"
        return run_logger(LoggerOptions(db=args.db, zenoh=zopts, site=name), stop)
    if cmd == "watch":
        from services.watch import watch

        return watch(args.keyexpr, zopts, stop, limit=args.limit)
    if cmd == "history":
        from services.watch import query_history

        params = {
            k: str(v)
            for k, v in (
                ("since", args.since),
                ("until", args.until),
                ("pair", args.pair),
                ("limit", args.limit),
            )
            if v is not None
        }
        rows = query_history(args.site_name, zopts, params)
        for r in rows:
            if args.json:
                print(json.dumps(r))
            else:
                print(
                    f"{r['t']:15.2f} {r['zone']:>8} {r['ids'][0]:>5}-{r['ids'][1]:<5} "
                    f"p {r['p']:.2f} in {r['in_s']:.2f} s"
                )
        if not args.json:
            print(f"{len(rows)} row(s)", file=sys.stderr)
        return 0
    raise AssertionError(cmd)  # pragma: no cover


SERVICE_COMMANDS = (
    "router",
    "detector",
    "tracker",
    "collision",
    "logger",
    "up",
    "watch",
    "history",
)


def _methods(text: str) -> tuple[str, ...]:
    from services.evaluate import METHODS

    if text.strip() == "all":
        return METHODS
    names = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in names if m not in METHODS]
    if bad or not names:
        raise ValueError(f"--method {text!r}: choose from {', '.join(METHODS)} or all")
    return names


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vtwin`` console script."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        return _run(args)
    except (ValueError, NotImplementedError, RuntimeError, OSError) as exc:
        # Bad input (a malformed site, paths or network file, a missing folder, an option
        # that needs a part not built yet): say what and where, no traceback.
        if args.verbose:
            raise
        print(f"vtwin {args.command}: error: {exc}", file=sys.stderr)
        return 1


def _run(args: argparse.Namespace) -> int:
    if args.command in SERVICE_COMMANDS:
        return _services(args)
    if args.command == "demo":
        from services.demo import run_demo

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
    if args.command == "twin":
        return _twin(args)
    if args.command == "eval":
        from services.evaluate import EvalOptions, evaluate_suite

        result = evaluate_suite(
            EvalOptions(
                suite=args.dir,
                source=args.source,
                paths=args.paths,
                noise_px=args.noise_px,
                alarm_p=args.alarm_p,
                progress=not args.json or sys.stderr.isatty(),  # bars go to stderr
                methods=_methods(args.method),
                scenarios=args.scenarios,
                out=args.out,
                workers=args.workers,
                model=args.model,
                det_cache=args.det_cache,
            )
        )
        if args.json:
            print(json.dumps(result))
        else:
            brief = {k: v for k, v in result.items() if k != "per_scenario"}
            print(json.dumps(brief, indent=2))
        return 0
    if args.command == "paths":
        from twin.pathbuild import PathBuildOptions, build_paths

        pmap = build_paths(
            PathBuildOptions(
                site=args.site,
                out=args.out,
                source=args.source,
                traversals=args.traversals,
                noise_px=args.noise_px,
                seed=args.seed,
                model=args.model,
                every=args.every,
            )
        )
        print(f"wrote {len(pmap)} paths to {args.out}")
        return 0
    if args.command == "bench" and args.bench == "render":
        from benchmarks.render import run as run_render

        width, height = (int(v) for v in args.size.lower().split("x"))
        result = run_render(width, height, args.vehicles, args.frames)
        print(json.dumps(result, indent=None if args.json else 2))
        return 0
    if args.command == "bench" and args.bench == "core":
        from benchmarks.core import run

        result = run(quick=args.quick)
        print(json.dumps(result, indent=None if args.json else 2))
        return 0
    if args.command == "bench" and args.bench == "detector":
        from benchmarks.detector import run as run_detector

        result = run_detector(args.model or DEFAULT_MODEL, frames=args.frames, quick=args.quick)
        print(json.dumps(result, indent=None if args.json else 2))
        return 0
    if args.command == "bench" and args.bench == "pipeline":
        from benchmarks.pipeline import run as run_pipeline

        result = run_pipeline(args.listen)
        print(json.dumps(result, indent=None if args.json else 2))
        return 0
    if args.command == "bench" and args.bench == "soak":
        from benchmarks.soak import run as run_soak

        result = run_soak(args.duration, args.warmup, args.listen, progress=not args.json)
        print(json.dumps(result, indent=None if args.json else 2))
        return 0
    if args.command == "train":
        from training.run import train_detector

        card = train_detector(
            args.out, steps=args.steps, seed=args.seed, cache=args.cache, workers=args.workers
        )
        print(f"wrote {args.out} and its model card {args.out.with_suffix('.md')}")
        print(json.dumps(card["held_out"] | {"spec": None}))
        return 0
    raise AssertionError(f"unhandled command {args.command!r}")  # pragma: no cover


def _twin(args: argparse.Namespace) -> int:
    if args.twin == "suite":
        from twin.suite import SuiteOptions, generate_suite

        try:
            width, height = (int(v) for v in args.size.lower().split("x"))
        except ValueError:
            print(f"vtwin: --size must look like 1280x720, got {args.size!r}", file=sys.stderr)
            return 2
        opts = SuiteOptions(
            out=args.out,
            net=args.net,
            cameras=args.cameras,
            scenarios=args.scenarios,
            seed=args.seed,
            duration=args.duration,
            fps=args.fps,
            collision_share=args.collision_share,
            video=not args.no_video,
            width=width,
            height=height,
            workers=args.workers,
            cameras_file=args.cameras_file,
        )
        manifest = generate_suite(opts)
        n_col = sum(len(s["collisions"]) for s in manifest["scenarios"])
        labels = [s["label"] for s in manifest["scenarios"]]
        print(
            f"wrote {args.out}/manifest.json: {labels.count('collision')} collision and "
            f"{labels.count('safe')} safe scenarios, {n_col} collisions"
        )
        return 0
    if args.twin == "net":
        from twin.network import generate_network

        print(f"wrote {generate_network(args.kind, args.out, args.seed)}")
        return 0
    if args.twin == "preview":
        from twin.preview import preview

        print(f"wrote {preview(args.dir, args.scenario, args.out, args.frame)}")
        return 0
    raise AssertionError(args.twin)  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
