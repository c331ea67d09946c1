"""The per-tick chain tracker -> association -> prediction -> collision, in process.

Services run the same stages in separate processes; evaluation, the demo and benchmarks run
them here, so every path through vtwin shares one implementation.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike

from vtwin.common.collision import CollisionConfig, CollisionRisk, assess_collisions
from vtwin.common.fusion import CameraView, ground_observations
from vtwin.common.messages import (
    CollisionMessage,
    DetectionsMessage,
    HypothesisMessage,
    TrackMessage,
    TracksMessage,
)
from vtwin.common.paths import PathMap
from vtwin.common.peers import PeerTracker
from vtwin.common.prediction import PredictionConfig, Predictions, Predictor
from vtwin.common.risk import RiskModel
from vtwin.common.site import SiteConfig
from vtwin.common.tracking import Tracker, TrackerConfig, TrackSnapshot

__all__ = [
    "CollisionStage",
    "FusionStage",
    "SitePipeline",
    "TickResult",
    "camera_views",
    "predictions_from_tracks",
    "tick_from_messages",
    "tracks_message",
]


@dataclass(frozen=True)
class TickResult:
    """What one tick produced."""

    t: float
    tracks: TrackSnapshot
    predictions: Predictions
    risks: list[CollisionRisk] = field(default_factory=list)
    stage_ms: dict[str, float] = field(default_factory=dict)


class SitePipeline:
    """Tracking, path association, prediction and collision assessment for one site."""

    def __init__(
        self,
        path_map: PathMap,
        tracker: TrackerConfig | None = None,
        prediction: PredictionConfig | None = None,
        collision: CollisionConfig | None = None,
        peer: PeerTracker | None = None,
    ) -> None:
        """``peer`` replaces our tracker (``tracker`` settings are then unused): see
        :mod:`vtwin.common.peers`."""
        self.tracker: PeerTracker = peer if peer is not None else Tracker(tracker)
        self.predictor = Predictor(path_map, prediction)
        self.collision = collision or CollisionConfig()

    def step(self, t: float, centroids: ArrayLike, collisions: bool = True) -> TickResult:
        """One tick on this frame's ground-plane centroids ``(M, 2)`` metres.

        ``collisions=False`` stops after prediction (the tracker service leaves the collision
        test to the collision service)."""
        t0 = time.perf_counter()
        snap = self.tracker.update(t, centroids)
        t1 = time.perf_counter()
        # Only tracks detected lately are predicted (see PredictionConfig.max_coast_s); the
        # others coast, keeping their history.
        live = snap.confirmed
        coasting = self.predictor.config.coasting(t, snap.last_hit)
        pred = self.predictor.predict(
            t, snap.ids[live], snap.xy[live], snap.velocity[live], coasting[live]
        )
        t2 = time.perf_counter()
        risks = assess_collisions(pred, self.collision) if collisions else []
        t3 = time.perf_counter()
        stage_ms = {
            "tracking": (t1 - t0) * 1e3,
            "association_prediction": (t2 - t1) * 1e3,
            "collision": (t3 - t2) * 1e3,
        }
        return TickResult(t=t, tracks=snap, predictions=pred, risks=risks, stage_ms=stage_ms)


# ---- the stages as the services run them --------------------------------------------------------


def camera_views(site: SiteConfig) -> list[CameraView]:
    """Fusion's view of every camera of the site, in site order."""
    return [
        CameraView(c.id, c.image_to_world(), c.image_size[0], c.image_size[1], c.centre())
        for c in site.cameras
    ]


def tracks_message(
    seq: int, tick: TickResult, seen_by: Sequence[tuple[str, ...]], horizon_s: float
) -> TracksMessage:
    """The tracks message of one tick: confirmed tracks, their cameras and hypotheses."""
    snap, pred = tick.tracks, tick.predictions
    weight = pred.weight if pred.weight is not None else np.ones(len(pred))
    accel = pred.accel if pred.accel is not None else np.full(len(pred), np.nan)
    hyps: dict[int, list[HypothesisMessage]] = {}
    for h in range(len(pred)):
        hyps.setdefault(int(pred.owner[h]), []).append(
            HypothesisMessage(
                path=pred.path_ids[int(pred.path[h])],
                index=int(pred.index[h]),
                future=pred.future[h],
                w=float(weight[h]),
                s=float(pred.s[h]),
                v=float(pred.speed[h]),
                a=float(accel[h]) if np.isfinite(accel[h]) else None,
            )
        )
    tracks = []
    for k in np.flatnonzero(snap.confirmed):
        tid = int(snap.ids[k])
        vx, vy = (float(v) for v in snap.velocity[k])
        det = int(snap.det[k])
        cams = seen_by[det] if 0 <= det < len(seen_by) else ()
        tracks.append(
            TrackMessage(
                id=tid,
                xy=(float(snap.xy[k, 0]), float(snap.xy[k, 1])),
                speed=float(np.hypot(vx, vy)),
                heading=float(np.arctan2(vy, vx)),
                cams=tuple(cams),
                hyps=tuple(hyps.get(tid, ())),
            )
        )
    return TracksMessage(seq=seq, t=tick.t, horizon_s=horizon_s, tracks=tuple(tracks))


def predictions_from_tracks(msg: TracksMessage) -> Predictions:
    """The hypotheses a tracks message carries, as the collision test takes them.

    Tracks without hypotheses (not on any path) take no part. Future points are evenly spaced
    over ``horizon_s``; all hypotheses must have the same number of points.
    """
    rows = [(tr.id, h) for tr in msg.tracks for h in tr.hyps]
    n = len(rows[0][1].future) if rows else 0
    times = msg.horizon_s * np.arange(1, n + 1) / max(n, 1)
    path_ids = tuple(sorted({h.path for _, h in rows}))
    if not rows:
        return Predictions.empty(np.zeros(0), ())
    if any(len(h.future) != n for _, h in rows):
        raise ValueError("hypotheses of one tracks message must have the same number of points")
    index_of = {p: k for k, p in enumerate(path_ids)}
    owner = np.array([tid for tid, _ in rows], dtype=np.int64)
    w = np.array([h.w for _, h in rows], dtype=np.float64)
    # Weights sum to 1 per vehicle; a sender that gave none (all 1) gets a uniform share.
    sums = np.zeros(len(rows))
    for tid in np.unique(owner):
        sel = owner == tid
        sums[sel] = w[sel].sum()
    w = np.where(sums > 0, w / np.where(sums > 0, sums, 1.0), 0.0)
    future = np.stack([h.future for _, h in rows]).astype(np.float64)
    # Speed now, as the braking test needs it: the sender's, else the first step of the forecast.
    if n >= 2:
        step = np.hypot(*(future[:, 1] - future[:, 0]).T)
        speed = step / (times[1] - times[0])
    else:
        speed = np.zeros(len(rows))
    speed = np.array(
        [h.v if h.v is not None else sp for (_, h), sp in zip(rows, speed, strict=True)]
    )
    return Predictions(
        owner=owner,
        path=np.array([index_of[h.path] for _, h in rows], dtype=np.int64),
        index=np.array([h.index for _, h in rows], dtype=np.int64),
        s=np.array([np.nan if h.s is None else h.s for _, h in rows], dtype=np.float64),
        speed=speed,
        future=future,
        times=times,
        path_ids=path_ids,
        weight=w,
        accel=np.array([np.nan if h.a is None else h.a for _, h in rows], dtype=np.float64),
    )


class FusionStage:
    """The tracker service's work per tick: detections of all cameras -> tracks message."""

    def __init__(
        self,
        site: SiteConfig,
        path_map: PathMap,
        peer: PeerTracker | None = None,
        previous: bool = False,
    ) -> None:
        """``previous``: the route weights of the previous release (no speed-profile or heading
        cue, no weight floor, no memory of the way a stopped vehicle came), for ``vtwin eval
        --method kinematic``."""
        thr = site.thresholds
        self.site = site
        self.views = camera_views(site)
        self._index = {v.id: k for k, v in enumerate(self.views)}
        self.fusion = thr.fusion()
        prediction = thr.prediction(site.fps)
        if previous:
            prediction = replace(
                prediction,
                turn_lateral=None,
                weight_floor=0.0,
                evidence_s=None,
                turn_prior=False,
                continue_paths=False,
                arrival_m=None,
                heading_m=None,
                reverse_m=None,
            )
        self.pipeline = SitePipeline(
            path_map, thr.tracker(), prediction, thr.collision(), peer=peer
        )
        self.seq = 0

    def step(
        self, t: float, frames: Mapping[str, DetectionsMessage]
    ) -> tuple[TracksMessage, TickResult]:
        """One tick from the detections of the cameras that sent a frame for it. A frame of
        another size than the site's camera (a stream scaled down, say) is scaled to it."""
        pts, seen_by = self.observe(frames)
        return self.step_points(t, pts, seen_by)

    def step_points(
        self, t: float, pts: np.ndarray, seen_by: Sequence[tuple[str, ...]]
    ) -> tuple[TracksMessage, TickResult]:
        """One tick from ground points already fused (``seen_by``: the cameras of each)."""
        tick = self.pipeline.step(t, pts, collisions=False)
        out = tracks_message(self.seq, tick, seen_by, self.site.thresholds.horizon_s)
        self.seq += 1
        return out, tick

    def observe(
        self, frames: Mapping[str, DetectionsMessage]
    ) -> tuple[np.ndarray, list[tuple[str, ...]]]:
        """Ground points of one tick's frames, and the cameras that saw each."""
        boxes: list[np.ndarray] = [np.zeros((0, 6)) for _ in self.views]
        classes: list[Mapping[int, str] | None] = [None for _ in self.views]
        for cam, msg in frames.items():
            k = self._index.get(cam)
            if k is not None:
                b, v = msg.boxes, self.views[k]
                if msg.size != (v.width, v.height) and len(b):
                    b = b.copy()
                    b[:, [0, 2]] *= v.width / msg.size[0]
                    b[:, [1, 3]] *= v.height / msg.size[1]
                boxes[k] = b
                classes[k] = msg.classes
        return ground_observations(self.views, boxes, self.fusion, classes)


class CollisionStage:
    """The collision service's work per tracks message: risks -> collision messages.

    With a :class:`vtwin.common.risk.RiskModel` (``model``) the risks follow the site's rules
    and signals, with the rear-end rule and the alarm rule; without one, the kinematic test
    alone (the previous method). A pair is published every tick while ``p > 0`` and once with
    ``p = 0`` when its risk clears.
    """

    def __init__(
        self,
        config: CollisionConfig,
        zone_of: Callable[[tuple[float, float]], str],
        model: RiskModel | None = None,
        alarm_p: float = 0.5,
    ):
        self.config = config
        self.zone_of = zone_of
        self.model = model
        self.alarm_p = alarm_p
        self._active: dict[tuple[int, int], CollisionMessage] = {}
        # Per traffic light, states not yet applied, by capture time.
        self._signals: dict[str, list[tuple[float, str]]] = {}
        self._applied: dict[str, float] = {}  # capture time of the state in force

    @classmethod
    def for_site(
        cls, site: SiteConfig, path_map: PathMap | None = None, kinematic: bool = False
    ) -> CollisionStage:
        """The stage as the collision service runs it on ``site``: its thresholds and zones,
        the rules of the road along ``path_map`` (:meth:`vtwin.common.site.SiteConfig.rules`;
        none without a path map) and which way each of its paths drives, or the kinematic
        test alone."""
        thr = site.thresholds
        model = None
        if not kinematic:
            rules = site.rules(path_map) if path_map is not None else None
            model = RiskModel(
                thr.collision(), rules, thr.risk(), thr.alarm(site.fps), path_map=path_map
            )
        return cls(thr.collision(), lambda xy: site.zone_of([xy]), model, thr.alarm_p)

    def set_signal(self, tls: str, state: str, t: float | None = None) -> None:
        """A signal state from the feed (ignored by the kinematic test). With its capture
        time ``t`` it applies from the first tick at or after ``t`` (a feed that runs ahead of
        the cameras changes nothing early); without, at once."""
        if self.model is None:
            return
        if t is None:
            self.model.set_signal(tls, state)
            return
        pending = self._signals.setdefault(tls, [])
        if t <= self._applied.get(tls, -np.inf) or (t, state) in pending:
            return  # a feed that repeats itself (for late joiners) changes nothing
        pending.append((t, state))
        pending.sort(key=lambda x: x[0])
        del pending[:-64]  # a feed far ahead of the tracks: keep the latest states only

    def _unseen_hold(self, msg: TracksMessage, risks: list[CollisionRisk]) -> list[CollisionRisk]:
        """A track no camera saw this tick (coasting on its forecast: occluded, or gone from
        view) raises no risk: a pair with one holds at most the ``p`` it had when last
        published, and a pair not already published does not start. (From truth boxes, the
        tracks of vehicles that had just left the network, coasting on, were one cause of the
        held-out suite's false alarms.)"""
        unseen = {tr.id for tr in msg.tracks if not tr.cams}
        if not unseen:
            return risks
        out = []
        for r in risks:
            if r.ids[0] not in unseen and r.ids[1] not in unseen:
                out.append(r)
                continue
            last = self._active.get(r.ids)
            if last is None:
                continue
            p = min(r.p, last.p)
            out.append(replace(r, p=p, level=min(r.alarm_level, p)))
        return out

    def _apply_signals(self, t: float) -> None:
        assert self.model is not None
        for tls, pending in self._signals.items():
            due = [(when, st) for when, st in pending if when <= t + 1e-6]
            if due:
                self._applied[tls], state = due[-1]
                self.model.set_signal(tls, state)
                pending[:] = [(w, st) for w, st in pending if w > t + 1e-6]

    def step(self, msg: TracksMessage) -> tuple[list[CollisionMessage], list[CollisionRisk]]:
        pred = predictions_from_tracks(msg)
        if self.model is not None:
            self._apply_signals(msg.t)
            positions = {tr.id: tr.xy for tr in msg.tracks}
            risks = self._unseen_hold(msg, self.model.assess(pred, positions))
        else:
            risks = assess_collisions(pred, self.config)
        out: list[CollisionMessage] = []
        now: dict[tuple[int, int], CollisionMessage] = {}
        for r in risks:
            at = (float(r.at[0]), float(r.at[1]))
            m = CollisionMessage(
                t=msg.t,
                ids=r.ids,
                p=float(r.p),
                n_comb=int(r.n_comb),
                n_col=int(r.n_col),
                paths=r.paths,
                at=at,
                in_s=max(0.0, float(r.in_s)),
                zone=self.zone_of(at),
                kind=r.kind or None,
                yields=r.yields if r.yields >= 0 else None,
                alarm=r.alarm_level >= self.alarm_p if self.model is not None else None,
            )
            now[r.ids] = m
            out.append(m)
        for ids, last in self._active.items():
            if ids not in now:
                out.append(
                    CollisionMessage(
                        t=msg.t,
                        ids=ids,
                        p=0.0,
                        n_comb=last.n_comb,
                        n_col=0,
                        paths=last.paths,
                        at=last.at,
                        in_s=0.0,
                        zone=last.zone,
                        kind=last.kind,
                        yields=last.yields,
                        alarm=False if last.alarm is not None else None,
                    )
                )
        self._active = now
        return out, risks


def tick_from_messages(
    tracks: TracksMessage, collisions: Sequence[CollisionMessage], t: float | None = None
) -> TickResult:
    """What a subscriber to tracks and collisions knows of one tick, as a :class:`TickResult`
    (for annotation and scoring); ``t`` overrides the tick time (e.g. scenario-relative)."""
    n = len(tracks.tracks)
    ids = np.array([tr.id for tr in tracks.tracks], dtype=np.int64)
    xy = np.array([tr.xy for tr in tracks.tracks], dtype=np.float64).reshape(n, 2)
    vel = np.array(
        [(tr.speed * np.cos(tr.heading), tr.speed * np.sin(tr.heading)) for tr in tracks.tracks],
        dtype=np.float64,
    ).reshape(n, 2)
    when = tracks.t if t is None else t
    snap = TrackSnapshot(
        ids=ids,
        xy=xy,
        velocity=vel,
        confirmed=np.ones(n, dtype=bool),
        det=np.full(n, -1, dtype=np.int64),
        last_hit=np.full(n, when),
    )
    risks = [
        CollisionRisk(
            m.ids,
            m.p,
            m.n_comb,
            m.n_col,
            m.paths,
            m.at,
            m.in_s,
            m.kind or "",
            -1 if m.yields is None else m.yields,
        )
        for m in collisions
        if m.p > 0
    ]
    return TickResult(t=when, tracks=snap, predictions=predictions_from_tracks(tracks), risks=risks)
