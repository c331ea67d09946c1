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

    bench = sub.add_parser("bench", help="benchmarks that print JSON")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
    core = bench_sub.add_parser(
        "core",
        help="K-D tree vs linear search; tick cost at 10/50/200 vehicles vs the paper's algorithms",
    )
    core.add_argument("--json", action="store_true", help="print only the JSON object")
    core.add_argument("--quick", action="store_true", help="fewer repetitions (for tests)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vtwin`` console script."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    if args.command == "demo":
        from services.demo import run_demo

        summary = run_demo(args.out, seed=args.seed, quiet=args.quiet)
        print(f"wrote {args.out}/summary.json")
        for sc in summary["scenarios"]:
            warned = sum(c["warned_before"] for c in sc["true_collisions"])
            leads = [f"{c['lead_s']:.2f}s" for c in sc["true_collisions"] if c["lead_s"]]
            print(
                f"  {sc['id']:>9}: {len(sc['true_collisions'])} true collision(s), "
                f"{warned} warned before contact (lead {', '.join(leads) or '-'}), "
                f"{len(sc['false_alarm_pairs'])} false-alarm pair(s)"
            )
            print(f"             video {sc['video']}  picture {sc['picture']}")
        return 0
    if args.command == "bench" and args.bench == "core":
        from benchmarks.core import run

        result = run(quick=args.quick)
        print(json.dumps(result, indent=None if args.json else 2))
        return 0
    raise AssertionError(f"unhandled command {args.command!r}")  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
