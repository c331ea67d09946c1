"""The ``vtwin`` command: logging, the error wrapper and the list of commands.

Each command's options and what it runs live in its own module (``add_parser(sub)`` and
``run(args)``, defaults taken from that module's options dataclass); this module only lists
them. Building the parser imports only the module of the command named on the command line
(all of them for ``vtwin --help``), so starting a service does not load the twin or the
evaluation harness.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

__all__ = ["COMMANDS", "GROUPS", "HelpFormatter", "build_parser", "main"]

# Top-level commands: name -> the module that defines it.
COMMANDS: dict[str, str] = {
    "demo": "vtwin.harness.demo",
    "up": "vtwin.services.up",
    "router": "vtwin.services.router",
    "detector": "vtwin.services.detector",
    "tracker": "vtwin.services.tracker",
    "collision": "vtwin.services.collision",
    "logger": "vtwin.services.logger",
    "signals": "vtwin.services.signals",
    "watch": "vtwin.services.watch",
    "history": "vtwin.services.history",
    "eval": "vtwin.harness.evaluate",
    "calibrate": "vtwin.survey.calibrate",
    "track": "vtwin.survey.track",
}
# Command groups: name -> (help, {subcommand: module}).
GROUPS: dict[str, tuple[str, dict[str, str]]] = {
    "twin": (
        "the SUMO digital twin: scenario suites, networks and previews",
        {
            "suite": "vtwin.twin.suite",
            "net": "vtwin.twin.network",
            "preview": "vtwin.harness.preview",
        },
    ),
    "site": ("site files: check one", {"check": "vtwin.survey.sitecheck"}),
    "paths": (
        "path maps (Alg. 1): from the twin's driven routes, or learned from traffic",
        {"build": "vtwin.twin.pathbuild", "learn": "vtwin.survey.learn"},
    ),
    "bench": (
        "benchmarks that print JSON",
        {
            "core": "vtwin.benchmarks.core",
            "render": "vtwin.benchmarks.render",
            "detector": "vtwin.benchmarks.detector",
            "pipeline": "vtwin.benchmarks.pipeline",
            "soak": "vtwin.benchmarks.soak",
            "scale": "vtwin.benchmarks.scale",
            "real": "vtwin.benchmarks.real",
        },
    ),
    "train": (
        "train models (needs the 'train' extra: torch, onnx)",
        {"detector": "vtwin.training.run", "quantize": "vtwin.training.quantize"},
    ),
}
# The order `vtwin --help` lists them in.
ORDER = (
    "demo",
    "calibrate",
    "site",
    "track",
    "twin",
    "paths",
    "eval",
    "bench",
    "train",
    "router",
    "detector",
    "tracker",
    "collision",
    "logger",
    "signals",
    "up",
    "watch",
    "history",
)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every option's help ends with its default, unless the help already says it or there is
    none to say (no value, a flag, a required option); descriptions keep their line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "%(default)" in text
            or "default" in text.lower()
            or default in (None, False, argparse.SUPPRESS, [], ())
            or action.required
            or not action.option_strings
        ):
            return text
        return f"{text} (default: %(default)s)"


def _with_defaults(parser: argparse.ArgumentParser) -> None:
    """Give ``parser`` and every parser below it the house help format."""
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _with_defaults(child)


def _add(sub: argparse._SubParsersAction[argparse.ArgumentParser], module: str) -> None:
    importlib.import_module(module).add_parser(sub)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or, when ``argv`` names one, of that command only (the
    others are then absent, which ``argv`` does not need)."""
    words = [a for a in (argv or ()) if not a.startswith("-")]
    parser = argparse.ArgumentParser(
        prog="vtwin",
        description="Multi-camera vehicle tracking and collision prediction over a digital twin.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = words[0] if words and words[0] in ORDER else None
    for name in ORDER:
        if chosen is not None and name != chosen:
            continue
        if name in COMMANDS:
            _add(sub, COMMANDS[name])
            continue
        help_text, members = GROUPS[name]
        group = sub.add_parser(name, help=help_text)
        group_sub = group.add_subparsers(dest=name, metavar=name.upper(), required=True)
        picked = words[1] if chosen == name and len(words) > 1 else None
        for member, module in members.items():
            if picked in members and member != picked:
                continue
            _add(group_sub, module)
    _with_defaults(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vtwin`` console script."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        code: int = args.run(args)
        return code
    except KeyboardInterrupt:  # and vtwin.services.bus.Interrupted, a subclass
        # Ctrl-C or SIGTERM, start-up included. A Zenoh open still pending in its thread
        # would hold the interpreter at exit: leave at once.
        print(f"vtwin {args.command}: stopped", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(130)
    except (ValueError, NotImplementedError, RuntimeError, OSError) as exc:
        # Bad input (a malformed site, paths or network file, a missing folder, an option
        # that needs a part not built yet): say what and where, no traceback.
        if args.verbose:
            raise
        print(f"vtwin {args.command}: error: {exc}", file=sys.stderr)
        return 1
