"""``vtwin eval``: the pipeline's code, in process, over every scenario of a twin suite.

Each scenario's frames become observations once (:mod:`vtwin.harness.observations`); every
method named by ``--method`` (:mod:`vtwin.harness.methods`) then runs on the same observations
in the same run, scored against the truth (:mod:`vtwin.harness.scoring`). ``--out`` also writes
the report (:mod:`vtwin.harness.report`).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vtwin.common.evaluation import DetectionScorer, summarise_collisions, sweep_thresholds
from vtwin.common.jsonio import dumps
from vtwin.common.paths import PathMap
from vtwin.common.progress import bar_disabled
from vtwin.common.site import SiteConfig
from vtwin.harness.methods import METHODS
from vtwin.harness.observations import STREAMS, ObservationSource, observations
from vtwin.harness.scoring import (
    BRIEF,
    SWEEP,
    MethodTotals,
    ScenarioRun,
    by_kind,
    detection_summary,
    false_alarm_causes,
    seen_in_time,
)
from vtwin.models import model_path
from vtwin.twin.pathbuild import suite_paths
from vtwin.twin.truth import SOURCES, ScenarioTruth

__all__ = ["EvalOptions", "add_parser", "evaluate_suite", "parse_methods", "run"]


@dataclass(frozen=True)
class EvalOptions:
    """What ``vtwin eval`` takes. ``methods``: each runs on the same observations in the same
    run (the first is the headline); see :data:`vtwin.harness.methods.METHODS`."""

    suite: Path
    observing: ObservationSource = field(default_factory=ObservationSource)
    paths: Path | None = None  # default: suite/paths.json, built from truth if missing
    alarm_p: float | None = None  # default: the site's thresholds.alarm_p
    progress: bool = True
    methods: tuple[str, ...] = ("ours",)
    scenarios: int | None = None  # only the first N
    out: Path | None = None  # the report folder
    workers: int = 1  # scenarios run in parallel processes

    def __post_init__(self) -> None:
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ValueError(f"method must be among {', '.join(METHODS)}, got {bad or 'none'}")

    def alarm(self, site: SiteConfig) -> float:
        """The alarm threshold: ``alarm_p`` if given, else the site's."""
        return site.thresholds.alarm_p if self.alarm_p is None else self.alarm_p

    def command(self) -> str:
        """The ``vtwin eval`` command line that reproduces this run."""
        src = self.observing
        parts = ["vtwin eval", str(self.suite), "--from", src.source]
        parts += ["--method", ",".join(self.methods)]
        if self.scenarios:
            parts += ["--scenarios", str(self.scenarios)]
        if self.alarm_p is not None:
            parts += ["--alarm-p", str(self.alarm_p)]
        if src.source == "truth":
            parts += ["--noise-px", str(src.noise_px)]
        if src.det_cache is not None:
            parts += ["--det-cache", str(src.det_cache)]
        if src.stream != "main":
            parts += ["--stream", src.stream]
        return " ".join(parts + ["--out", str(self.out)])


_Job = tuple[EvalOptions, SiteConfig, PathMap, dict[str, Any]]


def _run_scenario(
    job: _Job,
) -> tuple[
    list[ScenarioRun], tuple[DetectionScorer, dict[str, DetectionScorer]], dict[str, list[float]]
]:
    """Every method on one scenario (a worker process's unit of work)."""
    opts, site, path_map, info = job
    sdir = opts.suite / info["id"]
    truth = ScenarioTruth.load(sdir / "truth.msgpack")
    alarm, min_visible = opts.alarm(site), opts.observing.min_visible
    runs = [ScenarioRun(site, path_map, info, truth, alarm, m, min_visible) for m in opts.methods]
    det_scorer = DetectionScorer(class_agnostic=True)
    per_camera = {c.id: DetectionScorer(class_agnostic=True) for c in site.cameras}
    obs_ms: dict[str, list[float]] = {}
    src = opts.observing
    for obs in observations(site, path_map, info, truth, sdir, src, det_scorer, per_camera):
        for name, ms in obs.stage_ms.items():
            obs_ms.setdefault(name, []).append(ms)
        for run in runs:
            run.step(obs)
    return [run.results_only() for run in runs], (det_scorer, per_camera), obs_ms


def check_suite(
    suite: Path, files: tuple[str, ...] = ("site.yaml", "manifest.json", "layout.json")
) -> None:
    """A folder ``vtwin eval`` can score (holding ``files``), or ValueError saying what a
    suite holds."""
    if not suite.is_dir():
        raise ValueError(
            f"{suite}: no such folder (make a suite with `vtwin twin suite --out DIR`)"
        )
    missing = [n for n in files if not (suite / n).is_file()]
    if missing:
        raise ValueError(
            f"{suite}: not a twin suite (no {', '.join(missing)}); a suite made by `vtwin twin "
            "suite --out DIR` holds site.yaml, manifest.json, layout.json, the network and one "
            "folder per scenario with truth.msgpack and the camera videos"
        )


def evaluate_suite(opts: EvalOptions) -> dict[str, Any]:
    """Run every scenario, every method on the same observations; the metrics of the first
    method (per scenario and overall), with ``compare`` holding every method's headline figures
    when there are several; ``out`` also writes the report."""
    suite = opts.suite
    check_suite(suite, ("site.yaml",))
    site = SiteConfig.load(suite / "site.yaml")  # a malformed site names its key first
    check_suite(suite)
    manifest = json.loads((suite / "manifest.json").read_text())
    src = opts.observing
    if src.source == "video" and src.stream == "sub" and "substream" not in manifest:
        raise ValueError(
            f"{suite}: --stream sub, but this suite has no sub-streams (make it with "
            "`vtwin twin suite --substream 640x360`)"
        )
    rates = sorted({float(i["fps"]) for i in manifest["scenarios"]} - {site.fps})
    if rates:
        raise ValueError(
            f"{suite}: site.yaml says fps {site.fps:g}, but scenarios were rendered at "
            f"{', '.join(f'{r:g}' for r in rates)} fps; the method counts its ticks at the "
            "site's fps, so set site.yaml's fps to the scenarios' rate"
        )
    path_map = suite_paths(suite, opts.paths, opts.progress)
    det_scorer = DetectionScorer(class_agnostic=True)
    per_camera = {c.id: DetectionScorer(class_agnostic=True) for c in site.cameras}
    totals = {m: MethodTotals() for m in opts.methods}
    obs_ms: dict[str, list[float]] = {}
    alarm = opts.alarm(site)
    chosen = manifest["scenarios"][: opts.scenarios] if opts.scenarios else manifest["scenarios"]
    jobs = [(opts, site, path_map, info) for info in chosen]
    if opts.workers > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(opts.workers, len(jobs))) as pool:
            done = pool.map(_run_scenario, jobs)
            results = list(
                tqdm(done, total=len(jobs), desc="eval", disable=bar_disabled(opts.progress))
            )
    else:
        results = [
            _run_scenario(j) for j in tqdm(jobs, desc="eval", disable=bar_disabled(opts.progress))
        ]
    for runs, (sc_det, sc_cams), sc_obs in results:
        det_scorer.absorb(sc_det)
        for cam, scorer in sc_cams.items():
            per_camera[cam].absorb(scorer)
        for name, v in sc_obs.items():
            obs_ms.setdefault(name, []).extend(v)
        for run in runs:
            totals[run.method].absorb(run)
    summaries = {}
    source = opts.observing.source
    det: dict[str, Any] = {}  # the same for every method
    if source == "video":
        det = {**detection_summary(det_scorer)}
        det["det_recall_per_camera"] = {
            cam: detection_summary(s)["det_recall"] for cam, s in per_camera.items()
        }
    for m, tot in totals.items():
        stages = {**obs_ms, **{k: v for k, v in tot.stage_ms.items() if k != "method_total"}}
        summaries[m] = {
            "source": source,
            "method": m,
            "alarm_p": alarm,
            "noise_px": opts.observing.noise_px,
            "scenarios": len(tot.outcomes),
            **summarise_collisions(tot.outcomes),
            **tot.scorer.summary(),
            **det,
            "ms_per_frame": float(np.mean(tot.stage_ms.get("method_total", [np.nan]))),
            "stage_ms_p50": {k: float(np.median(v)) for k, v in stages.items() if v},
            "stage_ms_p99": {k: float(np.percentile(v, 99)) for k, v in stages.items() if v},
            "sweep": sweep_thresholds(tot.outcomes, SWEEP),
            "by_kind": by_kind(tot),
            "false_alarm_causes": false_alarm_causes(tot.per_scenario),
            "seen_3s": seen_in_time(tot.per_scenario),
            "leads_s": sorted(
                lead
                for o in tot.outcomes
                for pair in o.contacts
                if (lead := o.warned_before(pair)) is not None
            ),
            "per_scenario": tot.per_scenario,
        }
    result = dict(summaries[opts.methods[0]])
    if len(opts.methods) > 1:
        result["compare"] = {m: {k: s[k] for k in BRIEF} for m, s in summaries.items()}
    if opts.out is not None:
        from vtwin.harness.report import ReportInputs, write_report

        inputs = ReportInputs(opts.out, opts.command(), opts.suite, opts.observing)
        result["report"] = str(write_report(inputs, site, path_map, manifest, summaries))
    return result


def parse_methods(text: str) -> tuple[str, ...]:
    """``--method``: comma-separated names of :data:`METHODS`, or ``all``."""
    if text.strip() == "all":
        return METHODS
    names = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in names if m not in METHODS]
    if bad or not names:
        raise ValueError(f"--method {text!r}: choose from {', '.join(METHODS)} or all")
    return names


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "eval",
        help="run the pipeline's code over a twin suite and score it against ground truth",
        description="Collision detection rate, false alarms, lead time and tracking quality "
        "(MOTA, IDF1, HOTA in world coordinates) over every scenario of a suite.",
    )
    d, src = EvalOptions, ObservationSource
    p.add_argument("dir", type=Path, help="suite folder (vtwin twin suite --out DIR)")
    p.add_argument(
        "--from",
        dest="source",
        choices=SOURCES,
        default=src.source,
        help="noised ground-truth boxes, or the detector on the suite's videos",
    )
    p.add_argument(
        "--model",
        type=model_path,
        default=src.model,
        help="--from video: ONNX detector, a file or a shipped model's name (vtwin, vtwin-int8, "
        "vtwin-lite, vtwin-lite-int8; default: vtwin)",
    )
    p.add_argument(
        "--paths",
        type=Path,
        default=d.paths,
        help="paths file (default DIR/paths.json, built from truth if missing)",
    )
    p.add_argument("--noise-px", type=float, default=src.noise_px, help="box noise (truth), pixels")
    p.add_argument(
        "--alarm-p",
        type=float,
        default=d.alarm_p,
        help="alarm threshold (default: the site's thresholds.alarm_p)",
    )
    p.add_argument(
        "--method",
        default=",".join(d.methods),
        help="comma-separated methods, run on the same observations: ours (with the rules of "
        "the road), kinematic (the previous release's collision test), paper (Alg. 2-5 as "
        "written), ttc (constant-velocity TTC < 3 s on our tracks), norfair, bytetrack, ocsort "
        "(those trackers feeding our prediction and collision stages), or 'all'; the first is "
        "the headline, the rest go to 'compare'",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=d.workers,
        help="scenarios run in this many processes at once",
    )
    p.add_argument(
        "--det-cache",
        type=Path,
        default=src.det_cache,
        help="--from video: keep the detector's output here per scenario, model and video, and "
        "read it back on the next run (compare trackers or thresholds without re-detecting)",
    )
    p.add_argument(
        "--stream",
        choices=STREAMS,
        default=src.stream,
        help="--from video: the cameras' main videos, or the sub-streams a suite made with "
        "--substream keeps under <id>/sub/",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=d.out,
        help="write a report here: REPORT.md, plots, worst-case annotated videos",
    )
    p.add_argument(
        "--scenarios",
        type=int,
        default=d.scenarios,
        help="only the first N scenarios (the paper's method is slow)",
    )
    p.add_argument("--json", action="store_true", help="print only the JSON object")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    opts = EvalOptions(
        suite=args.dir,
        observing=ObservationSource(
            source=args.source,
            noise_px=args.noise_px,
            model=args.model,
            det_cache=args.det_cache,
            stream=args.stream,
        ),
        paths=args.paths,
        alarm_p=args.alarm_p,
        progress=not args.json or sys.stderr.isatty(),  # bars go to stderr
        methods=parse_methods(args.method),
        scenarios=args.scenarios,
        out=args.out,
        workers=args.workers,
    )
    result = evaluate_suite(opts)
    if args.json:
        print(dumps(result))
    else:
        print(dumps({k: v for k, v in result.items() if k != "per_scenario"}, indent=2))
    return 0
