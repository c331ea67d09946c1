"""``vtwin eval``: the pipeline's code, in process, over every scenario of a twin suite.

``--method paper`` runs the paper's Algorithms 2-5 as written instead of ours, on the same
observations; ``--method ttc`` a constant-velocity time-to-collision baseline on our tracks.
``--from truth`` feeds each camera's ground-truth boxes (vehicles at least ``min_visible``
visible, plus Gaussian pixel noise) through the same fusion, tracking,
association, prediction and collision code the services run. ``--from video`` runs the
committed ONNX detector (or ``--model``) on the suite's videos and then the tracker and
collision services' stages (:mod:`services.replay`); it adds detection mAP@0.5 and recall
against the truth boxes (vehicles at least half visible and ``min_box_px`` tall count; the
others are ignored).

A warning is a tick where a pair's ``p`` is at least the alarm threshold. Tracks are mapped to
true vehicles frame by frame (Hungarian, within 3 m), so a warning names a true pair. A true
collision counts when its contact point is inside some camera's view; it is *detected* when its
pair was warned before first contact; lead time is contact time minus first warning.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from common.collision import ttc_risks
from common.detection import Detector, DetectorConfig
from common.evaluation import (
    CollisionOutcome,
    DetectionScorer,
    TrackingScorer,
    assign_frame,
    summarise_collisions,
)
from common.fusion import ground_observations
from common.paths import PathMap
from common.pipeline import SitePipeline, TickResult, camera_views
from common.prediction import Predictions
from common.reference import ReferencePipeline
from common.site import SiteConfig, Thresholds
from common.tracking import TrackSnapshot
from twin.truth import ScenarioTruth

__all__ = ["EvalOptions", "FrameResult", "ScenarioRun", "evaluate_suite", "load_paths"]

MATCH_M = 3.0


@dataclass(frozen=True)
class EvalOptions:
    """What ``vtwin eval`` takes."""

    suite: Path
    source: str = "truth"
    paths: Path | None = None
    noise_px: float = 2.0
    min_visible: float = 0.3
    alarm_p: float | None = None
    seed: int = 0
    progress: bool = True
    method: str = "ours"
    scenarios: int | None = None
    model: Path | None = None  # --from video: the ONNX detector (default: ours)

    def __post_init__(self) -> None:
        if self.source not in ("truth", "video"):
            raise ValueError(f"source must be 'truth' or 'video', got {self.source!r}")
        if self.method not in ("ours", "paper", "ttc"):
            raise ValueError(f"method must be 'ours', 'paper' or 'ttc', got {self.method!r}")


def _visible(site: SiteConfig, xy: tuple[float, float]) -> bool:
    from common.geometry import apply_homography

    for c in site.cameras:
        h = np.linalg.inv(c.image_to_world())
        uv = apply_homography(h, np.array([xy]))[0]
        if 0 <= uv[0] < c.image_size[0] and 0 <= uv[1] < c.image_size[1]:
            return True
    return False


class TtcPipeline:
    """The constant-velocity time-to-collision baseline (``--method ttc``): our tracker, then
    every pair of live tracks with TTC < ``horizon_s`` (3 s, SUMO's SSM default) within ``d``
    is warned with ``p = 1``; no path maps, no prediction."""

    def __init__(self, path_map: PathMap, thr: Thresholds) -> None:
        self.pipe = SitePipeline(path_map, thr.tracker(), thr.prediction(), thr.collision())
        self.thr = thr

    def step(self, t: float, centroids: np.ndarray) -> TickResult:
        tick = self.pipe.step(t, centroids, collisions=False)
        t0 = time.perf_counter()
        snap = tick.tracks
        live = snap.confirmed & (t - snap.last_hit <= self.pipe.predictor.config.max_coast_s + 1e-9)
        risks = ttc_risks(
            snap.ids[live], snap.xy[live], snap.velocity[live], self.thr.d, self.thr.horizon_s
        )
        ms = {**tick.stage_ms, "collision": (time.perf_counter() - t0) * 1e3}
        return TickResult(t, snap, tick.predictions, risks, ms)


class PaperPipeline:
    """The paper's Algorithms 2-5 as written (:class:`common.reference.ReferencePipeline`)
    behind the same ``step`` as :class:`common.pipeline.SitePipeline`, for ``--method paper``:
    same fusion, same thresholds, same scoring."""

    def __init__(self, path_map: PathMap, thr: Thresholds, fps: float) -> None:
        self.ref = ReferencePipeline(
            {p.id: p.points for p in path_map.paths},
            thr.d_trk,
            thr.d_path,
            thr.history_l,
            thr.history_k,
            thr.n_future,
            thr.d,
            thr.dt,
            fps,
        )
        self._times = np.linspace(0.0, self.ref.horizon_s, thr.n_future)
        self._path_ids = path_map.ids

    def step(self, t: float, centroids: np.ndarray) -> TickResult:
        t0 = time.perf_counter()
        active, risks = self.ref.step(centroids)
        ms = (time.perf_counter() - t0) * 1e3
        ids = np.array(sorted(active), dtype=np.int64)
        xy = np.array([active[int(i)] for i in ids], dtype=np.float64).reshape(-1, 2)
        n = len(ids)
        snap = TrackSnapshot(
            ids=ids,
            xy=xy,
            velocity=np.zeros((n, 2)),
            confirmed=np.ones(n, dtype=bool),
            det=np.full(n, -1),
            last_hit=np.full(n, t),
        )
        return TickResult(
            t=t,
            tracks=snap,
            predictions=Predictions.empty(self._times, self._path_ids),
            risks=risks,
            # Alg. 2-5 run interleaved per vehicle: one figure for all of them, not a split.
            stage_ms={"paper_alg2_to_5": ms},
        )


@dataclass
class FrameResult:
    """One frame of one scenario: the tick, and which true vehicle each track is."""

    k: int
    t: float
    tick: TickResult
    to_truth: dict[int, int]
    fusion_ms: float
    stage_ms: dict[str, float] | None = None  # video source: detection and the later stages


@dataclass
class ScenarioRun:
    """Runs one scenario frame by frame and scores it as it goes."""

    site: SiteConfig
    path_map: PathMap
    info: dict[str, Any]
    truth: ScenarioTruth
    opts: EvalOptions
    scorer: TrackingScorer = field(default_factory=lambda: TrackingScorer(max_dist=MATCH_M))
    det_scorer: DetectionScorer = field(default_factory=lambda: DetectionScorer(True))
    outcome: CollisionOutcome = field(init=False)

    def __post_init__(self) -> None:
        vindex = {v.vid: k for k, v in enumerate(self.truth.vehicles)}
        contacts = {}
        for c in self.info["collisions"]:
            if _visible(self.site, (c["at"][0], c["at"][1])):
                a, b = sorted(vindex[i] for i in c["ids"])
                contacts[(a, b)] = float(c["t"])
        self.outcome = CollisionOutcome(self.info["id"], self.info["label"], contacts)

    @property
    def alarm_p(self) -> float:
        return self.site.thresholds.alarm_p if self.opts.alarm_p is None else self.opts.alarm_p

    def observable(self, k: int) -> set[int]:
        """Truth vehicles at least ``min_visible`` visible in some camera at frame ``k``."""
        seen: set[int] = set()
        for ci in range(len(self.site.cameras)):
            vidx, cam_boxes = self.truth.boxes(k, ci)
            seen |= {int(v) for v in vidx[cam_boxes[:, 4] >= self.opts.min_visible]}
        return seen

    def score(self, k: int, t: float, tick: TickResult) -> dict[int, int]:
        """Score one tick against frame ``k`` of the truth; returns track id -> truth index."""
        truth, out, alarm = self.truth, self.outcome, self.alarm_p
        observable = self.observable(k)
        vi, pose = truth.frame(k)
        obs = np.array([int(v) in observable for v in vi], dtype=bool)
        g_ids, g_xy = vi[obs].astype(np.int64), pose[obs, :2]
        live = tick.tracks.confirmed
        t_ids, t_xy = tick.tracks.ids[live], tick.tracks.xy[live]
        self.scorer.update(g_ids, g_xy, t_ids, t_xy)
        out.vehicle_minutes += len(g_ids) / truth.fps / 60.0
        r, c = assign_frame(g_xy, t_xy, MATCH_M)
        to_truth = {int(t_ids[cc]): int(g_ids[rr]) for rr, cc in zip(r, c, strict=True)}
        for risk in tick.risks:
            # An unmatched track stands for no true vehicle: name it by a negative id.
            ta = to_truth.get(risk.ids[0], -risk.ids[0])
            tb = to_truth.get(risk.ids[1], -risk.ids[1])
            pair = (min(ta, tb), max(ta, tb))
            out.first_any.setdefault(pair, float(t))
            if risk.p >= alarm:
                out.first_warning.setdefault(pair, float(t))
                out.warnings += 1
                if pair not in out.contacts:
                    out.false_warnings += 1
                    out.false_pairs.add(pair)
        return to_truth

    def frames(self) -> Iterator[FrameResult]:
        """Run the scenario from its source (noised truth boxes, or the detector on video)."""
        if self.opts.source == "video":
            yield from self._video_frames()
            return
        thr = self.site.thresholds
        views = camera_views(self.site)
        truth = self.truth
        rng = np.random.default_rng(self.opts.seed * 7919 + int(self.info.get("seed", 0)))
        pipe: SitePipeline | PaperPipeline | TtcPipeline
        if self.opts.method == "paper":
            pipe = PaperPipeline(self.path_map, thr, truth.fps)
        elif self.opts.method == "ttc":
            pipe = TtcPipeline(self.path_map, thr)
        else:
            pipe = SitePipeline(self.path_map, thr.tracker(), thr.prediction(), thr.collision())
        for k, t in enumerate(truth.frame_times):
            t0 = time.perf_counter()
            boxes = []
            for ci in range(len(views)):
                _, cam_boxes = truth.boxes(k, ci)
                keep = cam_boxes[:, 4] >= self.opts.min_visible
                noise = rng.normal(0.0, self.opts.noise_px, (int(keep.sum()), 4))
                boxes.append(cam_boxes[keep, :4] + noise)
            pts, _ = ground_observations(
                views, boxes, thr.ground_depth_m, min_box_px=thr.min_box_px
            )
            fusion_ms = (time.perf_counter() - t0) * 1e3
            tick = pipe.step(float(t), pts)
            to_truth = self.score(k, float(t), tick)
            yield FrameResult(k, float(t), tick, to_truth, fusion_ms)

    def _video_frames(self) -> Iterator[FrameResult]:
        from services.replay import replay_videos

        if self.opts.method != "ours":
            raise ValueError(
                "--from video runs our pipeline only (use --from truth for --method paper)"
            )
        det = self.detector()
        sdir = self.opts.suite / self.info["id"]
        for fr in replay_videos(self.site, self.path_map, sdir, det, self.truth.fps):
            if fr.k >= len(self.truth.frame_times):
                break
            to_truth = self.score(fr.k, fr.t, fr.tick)
            for ci, cam in enumerate(self.site.cameras):
                msg = fr.detections.get(cam.id)
                if msg is None:
                    continue
                _, tb = self.truth.boxes(fr.k, ci)
                b = msg.boxes
                self.det_scorer.add(
                    b[:, :4], b[:, 4], b[:, 5], tb[:, :4], np.zeros(len(tb)), tb[:, 4] < 0.5
                )
            yield FrameResult(fr.k, fr.t, fr.tick, to_truth, fr.stage_ms["detection"], fr.stage_ms)

    def detector(self) -> Detector:
        from services.detector import default_model

        return Detector(self.opts.model or default_model(), DetectorConfig(threads=1))

    def report(self) -> dict[str, Any]:
        s = self.scorer.summary()
        out, truth = self.outcome, self.truth
        return {
            "id": out.id,
            "label": out.label,
            "collisions": [
                {
                    "ids": [truth.vehicles[a].vid, truth.vehicles[b].vid],
                    "t": t,
                    "warned_before": out.warned_before((a, b)) is not None,
                    "lead_s": out.warned_before((a, b)),
                    "lead_any_p_s": out.warned_before((a, b), any_p=True),
                }
                for (a, b), t in sorted(out.contacts.items())
            ],
            "false_warning_pairs": len(out.false_pairs),
            "mota": s["mota"],
            "idf1": s["idf1"],
            "hota": s["hota"],
        }


def _det_summary(scorer: DetectionScorer) -> dict[str, float]:
    s = scorer.summary(DetectorConfig().score_threshold)
    return {"det_map50": s["map50"], "det_map50_95": s["map50_95"], "det_recall": s["recall"]}


def load_paths(opts: EvalOptions) -> PathMap:
    """The suite's path map; built from truth (and saved) when missing."""
    paths_file = opts.paths or opts.suite / "paths.json"
    if not paths_file.exists():
        from twin.pathbuild import PathBuildOptions, build_paths

        build_paths(
            PathBuildOptions(site=opts.suite / "site.yaml", out=paths_file, progress=opts.progress)
        )
    return PathMap.load(paths_file)


def evaluate_suite(opts: EvalOptions) -> dict[str, Any]:
    """Run every scenario and return the metrics (per scenario and overall)."""
    suite = opts.suite
    site = SiteConfig.load(suite / "site.yaml")
    path_map = load_paths(opts)
    manifest = json.loads((suite / "manifest.json").read_text())
    scorer = TrackingScorer(max_dist=MATCH_M)
    det_scorer = DetectionScorer(class_agnostic=True)
    outcomes: list[CollisionOutcome] = []
    stage_ms: dict[str, list[float]] = {"fusion": []}
    per_scenario = []
    alarm = site.thresholds.alarm_p
    chosen = manifest["scenarios"][: opts.scenarios] if opts.scenarios else manifest["scenarios"]
    for info in tqdm(chosen, desc="eval", disable=not opts.progress, file=sys.stderr):
        truth = ScenarioTruth.load(suite / info["id"] / "truth.msgpack")
        run = ScenarioRun(site, path_map, info, truth, opts)
        alarm = run.alarm_p
        for fr in run.frames():
            if fr.stage_ms is not None:
                for name, ms in fr.stage_ms.items():
                    stage_ms.setdefault(name, []).append(ms)
                continue
            stage_ms["fusion"].append(fr.fusion_ms)
            for name, ms in fr.tick.stage_ms.items():
                stage_ms.setdefault(name, []).append(ms)
        scorer.absorb(run.scorer)
        det_scorer.absorb(run.det_scorer)
        outcomes.append(run.outcome)
        per_scenario.append(run.report())
    summary: dict[str, Any] = {
        "source": opts.source,
        "method": opts.method,
        "alarm_p": alarm,
        "noise_px": opts.noise_px,
        "scenarios": len(outcomes),
        **summarise_collisions(outcomes),
        **scorer.summary(),
        **(_det_summary(det_scorer) if opts.source == "video" else {}),
        "stage_ms_p50": {k: float(np.median(v)) for k, v in stage_ms.items() if v},
        "per_scenario": per_scenario,
    }
    return summary
