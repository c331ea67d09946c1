"""``vtwin eval``: the pipeline's code, in process, over every scenario of a twin suite.

Each scenario's frames become *observations* once (fused ground points): from ``--from truth``,
each camera's ground-truth boxes (vehicles at least ``min_visible`` visible, plus Gaussian pixel
noise), or from ``--from video``, the committed ONNX detector (or ``--model``) on the suite's
videos, with detection mAP@0.5 and recall against the truth boxes (vehicles at least half
visible and ``min_box_px`` tall count; the others are ignored). Every method named by
``--method`` then runs on the same observations in the same run:

* ``ours``: the tracker and collision services' stages (:class:`WireChain`: tracks through
  msgpack, as on the bus);
* ``paper``: the paper's Algorithms 2-5 as written (:mod:`common.reference`);
* ``ttc``: a constant-velocity time-to-collision baseline on our tracks;
* ``norfair``, ``bytetrack``, ``ocsort``: those trackers in our tracker's place, then our
  association, prediction and collision stages (:mod:`common.peers`).

A warning is a tick where a pair's ``p`` is at least the alarm threshold. Tracks are mapped to
true vehicles frame by frame (Hungarian, within 3 m), so a warning names a true pair. A true
collision counts when its contact point is inside some camera's view; it is *detected* when its
pair was warned before first contact; lead time is contact time minus first warning.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import msgpack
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
    sweep_thresholds,
)
from common.fusion import ground_observations
from common.messages import MessageError, decode_detections, decode_tracks, encode
from common.paths import PathMap
from common.peers import PEERS, PeerTracker, make_peer
from common.pipeline import (
    CollisionStage,
    FusionStage,
    SitePipeline,
    TickResult,
    camera_views,
)
from common.prediction import Predictions
from common.reference import ReferencePipeline
from common.site import SiteConfig, Thresholds
from common.tracking import TrackSnapshot
from services.replay import DetectedFrame, detect_videos
from twin.truth import ScenarioTruth

__all__ = [
    "METHODS",
    "EvalOptions",
    "Observation",
    "ScenarioRun",
    "WireChain",
    "cached_detections",
    "evaluate_suite",
    "load_paths",
    "observations",
]

MATCH_M = 3.0


METHODS = ("ours", "paper", "ttc", *PEERS)


@dataclass(frozen=True)
class EvalOptions:
    """What ``vtwin eval`` takes. ``methods``: each runs on the same observations in the same
    run (the first is the headline); see :data:`METHODS`."""

    suite: Path
    source: str = "truth"
    paths: Path | None = None
    noise_px: float = 2.0
    min_visible: float = 0.3
    alarm_p: float | None = None
    seed: int = 0
    progress: bool = True
    methods: tuple[str, ...] = ("ours",)
    scenarios: int | None = None
    model: Path | None = None  # --from video: the ONNX detector (default: ours)
    out: Path | None = None  # --out: the report folder
    workers: int = 1  # scenarios run in parallel processes
    det_cache: Path | None = None  # --det-cache: detector output kept per video and model

    def __post_init__(self) -> None:
        if self.source not in ("truth", "video"):
            raise ValueError(f"source must be 'truth' or 'video', got {self.source!r}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ValueError(f"method must be among {', '.join(METHODS)}, got {bad or 'none'}")

    @property
    def method(self) -> str:
        return self.methods[0]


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

    def step(
        self, t: float, centroids: np.ndarray, seen_by: Sequence[tuple[str, ...]] = ()
    ) -> TickResult:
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

    def step(
        self, t: float, centroids: np.ndarray, seen_by: Sequence[tuple[str, ...]] = ()
    ) -> TickResult:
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


class WireChain:
    """Our stages as the tracker and collision services run them: fusion's ground points
    tracked (by our tracker, or a peer in its place), associated and predicted
    (:class:`common.pipeline.FusionStage`), the tracks message through msgpack, and the
    collision test on what was received (:class:`common.pipeline.CollisionStage`)."""

    def __init__(self, site: SiteConfig, path_map: PathMap, peer: PeerTracker | None = None):
        self.fusion = FusionStage(site, path_map, peer)
        self.collision = CollisionStage(site.thresholds.collision(), lambda xy: site.zone_of([xy]))

    def step(self, t: float, pts: np.ndarray, seen_by: Sequence[tuple[str, ...]]) -> TickResult:
        tracks, tick = self.fusion.step_points(t, pts, seen_by)
        t0 = time.perf_counter()
        _, risks = self.collision.step(decode_tracks(encode(tracks)))
        ms = {**tick.stage_ms, "collision": (time.perf_counter() - t0) * 1e3}
        return replace(tick, risks=risks, stage_ms=ms)


@dataclass(frozen=True)
class Observation:
    """One frame of a scenario as every method sees it: fused ground points, the cameras of
    each, and what making them cost (ms per stage)."""

    k: int
    t: float
    pts: np.ndarray
    seen_by: list[tuple[str, ...]]
    stage_ms: dict[str, float]


CACHE_FORMAT = 1


def _cache_key(site: SiteConfig, scenario_dir: Path, model: Path, fps: float) -> str:
    """Changes when the model's bytes, any camera's video (size, mtime) or the frame rate do."""
    h = hashlib.sha256(f"{CACHE_FORMAT}|{fps}".encode())
    h.update(hashlib.sha256(model.read_bytes()).digest())
    for c in site.cameras:
        st = (scenario_dir / f"{c.id}.mp4").stat()
        h.update(f"|{c.id}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def cached_detections(
    site: SiteConfig, scenario_dir: Path, model: Path, fps: float, cache: Path, frames: int
) -> Iterator[DetectedFrame]:
    """:func:`services.replay.detect_videos`, kept in ``cache`` per scenario, model and video
    (``--det-cache``): a second evaluation of the same videos with the same model (to compare
    trackers or thresholds) reads the detector's messages back instead of running it again.
    The first ``frames`` frames are detected and kept; the detection time reported is the one
    measured when the entry was made."""
    key = _cache_key(site, scenario_dir, model, fps)
    f = cache / f"{scenario_dir.name}-{frames}-{key}.msgpack"
    if f.is_file():
        try:
            for k, t, ms, msgs in msgpack.unpackb(f.read_bytes()):
                dets = {cam: decode_detections(b) for cam, b in msgs.items()}
                yield DetectedFrame(int(k), float(t), dets, float(ms))
            return
        except (ValueError, TypeError, msgpack.UnpackException, MessageError) as e:
            raise ValueError(f"{f}: unreadable detection cache entry ({e}); delete it") from e
    det = Detector(model, DetectorConfig(threads=1))
    rows = []
    for fr in detect_videos(site, scenario_dir, det, fps):
        if fr.k >= frames:
            break
        rows.append([fr.k, fr.t, fr.detection_ms, {c: encode(m) for c, m in fr.detections.items()}])
        yield fr
    cache.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(msgpack.packb(rows))
    tmp.replace(f)  # whole entries only, even with several workers


def observations(
    site: SiteConfig,
    path_map: PathMap,
    info: dict[str, Any],
    truth: ScenarioTruth,
    opts: EvalOptions,
    det_scorer: DetectionScorer | None = None,
) -> Iterator[Observation]:
    """A scenario's frames from its source: noised truth boxes, or the detector on the videos
    (scored against the truth boxes into ``det_scorer``)."""
    thr = site.thresholds
    if opts.source == "video":
        from services.detector import default_model

        model = opts.model or default_model()
        scenario_dir = opts.suite / info["id"]
        frames: Iterator[DetectedFrame]
        if opts.det_cache is not None:
            n = len(truth.frame_times)
            frames = cached_detections(site, scenario_dir, model, truth.fps, opts.det_cache, n)
        else:
            det = Detector(model, DetectorConfig(threads=1))
            frames = detect_videos(site, scenario_dir, det, truth.fps)
        observer = FusionStage(site, path_map)
        for fr in frames:
            if fr.k >= len(truth.frame_times):
                return
            t0 = time.perf_counter()
            pts, seen_by = observer.observe(fr.detections)
            fusion_ms = (time.perf_counter() - t0) * 1e3
            if det_scorer is not None:
                for ci, cam in enumerate(site.cameras):
                    msg = fr.detections.get(cam.id)
                    if msg is not None:
                        _, tb = truth.boxes(fr.k, ci)
                        b = msg.boxes
                        det_scorer.add(
                            b[:, :4], b[:, 4], b[:, 5], tb[:, :4], np.zeros(len(tb)), tb[:, 4] < 0.5
                        )
            ms = {"detection": fr.detection_ms, "fusion": fusion_ms}
            yield Observation(fr.k, fr.t, pts, seen_by, ms)
        return
    views = camera_views(site)
    rng = np.random.default_rng(opts.seed * 7919 + int(info.get("seed", 0)))
    for k, t in enumerate(truth.frame_times):
        t0 = time.perf_counter()
        boxes = []
        for ci in range(len(views)):
            _, cam_boxes = truth.boxes(k, ci)
            keep = cam_boxes[:, 4] >= opts.min_visible
            noise = rng.normal(0.0, opts.noise_px, (int(keep.sum()), 4))
            boxes.append(cam_boxes[keep, :4] + noise)
        pts, seen_by = ground_observations(
            views, boxes, thr.ground_depth_m, min_box_px=thr.min_box_px
        )
        ms = {"fusion": (time.perf_counter() - t0) * 1e3}
        yield Observation(k, float(t), pts, seen_by, ms)


@dataclass
class ScenarioRun:
    """One method on one scenario: steps it on each observation and scores it as it goes."""

    site: SiteConfig
    path_map: PathMap
    info: dict[str, Any]
    truth: ScenarioTruth
    opts: EvalOptions
    method: str = "ours"
    keep_ticks: bool = False
    scorer: TrackingScorer = field(default_factory=lambda: TrackingScorer(max_dist=MATCH_M))
    outcome: CollisionOutcome = field(init=False)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    ticks: dict[int, TickResult] = field(default_factory=dict)

    def __post_init__(self) -> None:
        vindex = {v.vid: k for k, v in enumerate(self.truth.vehicles)}
        contacts = {}
        for c in self.info["collisions"]:
            if _visible(self.site, (c["at"][0], c["at"][1])):
                a, b = sorted(vindex[i] for i in c["ids"])
                contacts[(a, b)] = float(c["t"])
        self.outcome = CollisionOutcome(self.info["id"], self.info["label"], contacts)
        self._pipe: WireChain | PaperPipeline | TtcPipeline | None = None

    @property
    def alarm_p(self) -> float:
        return self.site.thresholds.alarm_p if self.opts.alarm_p is None else self.opts.alarm_p

    def pipeline(self) -> WireChain | PaperPipeline | TtcPipeline:
        if self._pipe is None:
            thr = self.site.thresholds
            if self.method == "paper":
                self._pipe = PaperPipeline(self.path_map, thr, self.truth.fps)
            elif self.method == "ttc":
                self._pipe = TtcPipeline(self.path_map, thr)
            elif self.method in PEERS:
                peer = make_peer(self.method, self.truth.fps, thr.tracker())
                self._pipe = WireChain(self.site, self.path_map, peer)
            else:
                self._pipe = WireChain(self.site, self.path_map)
        return self._pipe

    def step(self, obs: Observation) -> TickResult:
        """This method's tick on one observation, scored."""
        t0 = time.perf_counter()
        tick = self.pipeline().step(obs.t, obs.pts, obs.seen_by)
        total = (time.perf_counter() - t0) * 1e3
        self.score(obs.k, obs.t, tick)
        for name, ms in tick.stage_ms.items():
            self.stage_ms.setdefault(name, []).append(ms)
        self.stage_ms.setdefault("method_total", []).append(total)
        if self.keep_ticks:
            self.ticks[obs.k] = tick
        return tick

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
            out.record(pair, float(t), float(risk.p))
            if risk.p >= alarm:
                out.first_warning.setdefault(pair, float(t))
                out.warnings += 1
                if pair not in out.contacts:
                    out.false_warnings += 1
                    out.false_pairs.add(pair)
        return to_truth

    def _vid(self, i: int) -> str:
        """A truth index's vehicle id; a track matched to no vehicle (negative) as ``track:N``."""
        return self.truth.vehicles[i].vid if i >= 0 else f"track:{-i}"

    def report(self) -> dict[str, Any]:
        s = self.scorer.summary()
        out, truth = self.outcome, self.truth
        false_p = [out.max_p[p] for p in out.false_pairs]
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
                    "max_p": out.max_p.get((a, b), 0.0),
                }
                for (a, b), t in sorted(out.contacts.items())
            ],
            "false_warning_pairs": len(out.false_pairs),
            "false_pairs": [
                {
                    "ids": [self._vid(a), self._vid(b)],
                    "t": out.first_warning[(a, b)],
                    "max_p": out.max_p[(a, b)],
                }
                for a, b in sorted(out.false_pairs, key=lambda q: out.first_warning[q])
            ],
            "false_warnings": out.false_warnings,
            "max_false_p": max(false_p, default=0.0),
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


SWEEP = tuple(round(x, 2) for x in np.arange(0.05, 1.0001, 0.05))
BRIEF = (
    "collision_recall",
    "collision_recall_any_p",
    "false_alarm_rate",
    "false_warning_pairs_per_vehicle_minute",
    "median_lead_s",
    "p10_lead_s",
    "mota",
    "idf1",
    "hota",
    "ms_per_frame",
)


@dataclass
class _MethodTotals:
    scorer: TrackingScorer = field(default_factory=lambda: TrackingScorer(max_dist=MATCH_M))
    outcomes: list[CollisionOutcome] = field(default_factory=list)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    per_scenario: list[dict[str, Any]] = field(default_factory=list)

    def absorb(self, run: ScenarioRun) -> None:
        self.scorer.absorb(run.scorer)
        self.outcomes.append(run.outcome)
        for k, v in run.stage_ms.items():
            self.stage_ms.setdefault(k, []).extend(v)
        self.per_scenario.append(run.report())


def _run_scenario(
    job: tuple[EvalOptions, SiteConfig, PathMap, dict[str, Any]],
) -> tuple[list[ScenarioRun], DetectionScorer, dict[str, list[float]]]:
    """Every method on one scenario (a worker process's unit of work)."""
    opts, site, path_map, info = job
    truth = ScenarioTruth.load(opts.suite / info["id"] / "truth.msgpack")
    runs = [ScenarioRun(site, path_map, info, truth, opts, m) for m in opts.methods]
    det_scorer = DetectionScorer(class_agnostic=True)
    obs_ms: dict[str, list[float]] = {}
    for obs in observations(site, path_map, info, truth, opts, det_scorer):
        for name, ms in obs.stage_ms.items():
            obs_ms.setdefault(name, []).append(ms)
        for run in runs:
            run.step(obs)
    for run in runs:
        run._pipe = None  # results only: pipelines stay in the worker
    return runs, det_scorer, obs_ms


def evaluate_suite(opts: EvalOptions) -> dict[str, Any]:
    """Run every scenario, every method on the same observations; the metrics of the first
    method (per scenario and overall), with ``compare`` holding every method's headline figures
    when there are several. ``--out`` also writes the report (:mod:`services.report`)."""
    suite = opts.suite
    site = SiteConfig.load(suite / "site.yaml")
    path_map = load_paths(opts)
    manifest = json.loads((suite / "manifest.json").read_text())
    det_scorer = DetectionScorer(class_agnostic=True)
    totals = {m: _MethodTotals() for m in opts.methods}
    obs_ms: dict[str, list[float]] = {}
    alarm = site.thresholds.alarm_p if opts.alarm_p is None else opts.alarm_p
    chosen = manifest["scenarios"][: opts.scenarios] if opts.scenarios else manifest["scenarios"]
    jobs = [(opts, site, path_map, info) for info in chosen]
    if opts.workers > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(opts.workers, len(jobs))) as pool:
            done = pool.map(_run_scenario, jobs)
            results = list(tqdm(done, total=len(jobs), desc="eval", disable=not opts.progress))
    else:
        results = [_run_scenario(j) for j in tqdm(jobs, desc="eval", disable=not opts.progress)]
    for runs, sc_det, sc_obs in results:
        det_scorer.absorb(sc_det)
        for name, v in sc_obs.items():
            obs_ms.setdefault(name, []).extend(v)
        for run in runs:
            totals[run.method].absorb(run)
    summaries = {}
    det = _det_summary(det_scorer) if opts.source == "video" else {}  # the same for every method
    for m, tot in totals.items():
        stages = {**obs_ms, **{k: v for k, v in tot.stage_ms.items() if k != "method_total"}}
        summaries[m] = {
            "source": opts.source,
            "method": m,
            "alarm_p": alarm,
            "noise_px": opts.noise_px,
            "scenarios": len(tot.outcomes),
            **summarise_collisions(tot.outcomes),
            **tot.scorer.summary(),
            **det,
            "ms_per_frame": float(np.mean(tot.stage_ms.get("method_total", [np.nan]))),
            "stage_ms_p50": {k: float(np.median(v)) for k, v in stages.items() if v},
            "stage_ms_p99": {k: float(np.percentile(v, 99)) for k, v in stages.items() if v},
            "sweep": sweep_thresholds(tot.outcomes, SWEEP),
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
        from services.report import write_report

        result["report"] = str(write_report(opts, site, path_map, manifest, summaries))
    return result
