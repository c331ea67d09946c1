"""The ``vtwin`` command."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["build_parser", "main"]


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
        help="run the whole method on a collision and a safe scenario, write videos and PNGs",
        description="Build path maps, run a collision and a safe near-miss scenario through "
        "tracking, prediction and collision assessment, and write annotated videos, PNGs and "
        "summary.json.",
    )
    demo.add_argument("--out", type=Path, default=Path("vtwin-demo"), help="output folder")
    demo.add_argument("--seed", type=int, default=7, help="random seed")
    demo.add_argument("--quiet", action="store_true", help="no progress bars or live warnings")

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
        choices=("ours", "paper"),
        default="ours",
        help="our tracker/prediction/collision, or the paper's Alg. 2-5 as written",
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
    return parser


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
    if args.command == "demo":
        from services.demo import run_demo

        summary = run_demo(args.out, seed=args.seed, quiet=args.quiet)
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
                progress=not args.json,
                method=args.method,
                scenarios=args.scenarios,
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
    if args.twin == "preview":
        from twin.preview import preview

        print(f"wrote {preview(args.dir, args.scenario, args.out, args.frame)}")
        return 0
    raise AssertionError(args.twin)  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
