"""The methods ``vtwin eval`` compares, each behind the same ``step(t, points, seen_by)``:

* ``ours``: the tracker and collision services' stages (:class:`WireChain`: tracks through
  msgpack, as on the bus), with the site's rules of the road and its signal states
  (:mod:`vtwin.common.risk`);
* ``kinematic``: the same stages with the previous collision test, the forecast alone;
* ``paper``: the paper's Algorithms 2-5 as written (:mod:`vtwin.common.reference`);
* ``ttc``: a constant-velocity time-to-collision baseline on our tracks;
* ``norfair``, ``bytetrack``, ``ocsort``: those trackers in our tracker's place, then our
  association, prediction and collision stages (:mod:`vtwin.common.peers`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Protocol

import numpy as np

from vtwin.common.collision import ttc_risks
from vtwin.common.messages import decode_tracks, encode
from vtwin.common.paths import PathMap
from vtwin.common.peers import PEERS, PeerTracker, make_peer
from vtwin.common.pipeline import CollisionStage, FusionStage, SitePipeline, TickResult
from vtwin.common.prediction import Predictions
from vtwin.common.reference import ReferencePipeline
from vtwin.common.site import SiteConfig, Thresholds
from vtwin.common.tracking import TrackSnapshot

__all__ = ["METHODS", "Method", "PaperPipeline", "TtcPipeline", "WireChain", "make_method"]

METHODS = ("ours", "kinematic", "paper", "ttc", *PEERS)


class Method(Protocol):
    """One method's tick: fused ground points ``(N, 2)`` metres at time ``t`` (and the
    cameras that saw each) to tracks, predictions and risks."""

    def step(
        self,
        t: float,
        pts: np.ndarray,
        seen_by: Sequence[tuple[str, ...]],
        signals: Mapping[str, str] | None = None,
    ) -> TickResult: ...


class TtcPipeline:
    """The constant-velocity time-to-collision baseline (``--method ttc``): our tracker, then
    every pair of live tracks with TTC < ``horizon_s`` (3 s, SUMO's SSM default) within ``d``
    is warned with ``p = 1``; no path maps, no prediction."""

    def __init__(self, path_map: PathMap, thr: Thresholds, fps: float) -> None:
        self.pipe = SitePipeline(path_map, thr.tracker(), thr.prediction(fps), thr.collision())
        self.thr = thr

    def step(
        self,
        t: float,
        centroids: np.ndarray,
        seen_by: Sequence[tuple[str, ...]] = (),
        signals: Mapping[str, str] | None = None,
    ) -> TickResult:
        tick = self.pipe.step(t, centroids, collisions=False)
        t0 = time.perf_counter()
        snap = tick.tracks
        live = snap.confirmed & ~self.pipe.predictor.config.coasting(t, snap.last_hit)
        risks = ttc_risks(
            snap.ids[live], snap.xy[live], snap.velocity[live], self.thr.d, self.thr.horizon_s
        )
        ms = {**tick.stage_ms, "collision": (time.perf_counter() - t0) * 1e3}
        return TickResult(t, snap, tick.predictions, risks, ms)


class PaperPipeline:
    """The paper's Algorithms 2-5 as written (:class:`vtwin.common.reference.ReferencePipeline`)
    behind the same ``step`` as :class:`vtwin.common.pipeline.SitePipeline`, for ``--method paper``:
    same fusion, same thresholds, same scoring."""

    def __init__(self, path_map: PathMap, thr: Thresholds, fps: float) -> None:
        self.ref = ReferencePipeline(
            {p.id: p.points for p in path_map.paths},
            thr.d_trk,
            thr.d_path,
            thr.history_l,
            thr.history_k(fps),
            thr.n_future,
            thr.d,
            thr.dt,
            fps,
        )
        self._times = np.linspace(0.0, self.ref.horizon_s, thr.n_future)
        self._path_ids = path_map.ids

    def step(
        self,
        t: float,
        centroids: np.ndarray,
        seen_by: Sequence[tuple[str, ...]] = (),
        signals: Mapping[str, str] | None = None,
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
    (:class:`vtwin.common.pipeline.FusionStage`), the tracks message through msgpack, and the
    collision test on what was received (:class:`vtwin.common.pipeline.CollisionStage`)."""

    def __init__(
        self,
        site: SiteConfig,
        path_map: PathMap,
        peer: PeerTracker | None = None,
        kinematic: bool = False,
    ):
        self.fusion = FusionStage(site, path_map, peer, previous=kinematic)
        self.collision = CollisionStage.for_site(site, path_map, kinematic=kinematic)

    def step(
        self,
        t: float,
        pts: np.ndarray,
        seen_by: Sequence[tuple[str, ...]],
        signals: Mapping[str, str] | None = None,
    ) -> TickResult:
        for tls, state in (signals or {}).items():
            self.collision.set_signal(tls, state)
        tracks, tick = self.fusion.step_points(t, pts, seen_by)
        t0 = time.perf_counter()
        _, risks = self.collision.step(decode_tracks(encode(tracks)))
        ms = {**tick.stage_ms, "collision": (time.perf_counter() - t0) * 1e3}
        return replace(tick, risks=risks, stage_ms=ms)


def make_method(name: str, site: SiteConfig, path_map: PathMap, fps: float) -> Method:
    """The method called ``name`` (one of :data:`METHODS`) on a site at ``fps`` frames/s."""
    thr = site.thresholds
    if name == "paper":
        return PaperPipeline(path_map, thr, fps)
    if name == "ttc":
        return TtcPipeline(path_map, thr, fps)
    if name in PEERS:
        return WireChain(site, path_map, make_peer(name, fps, thr.tracker()))
    if name == "ours":
        return WireChain(site, path_map)
    if name == "kinematic":
        return WireChain(site, path_map, kinematic=True)
    raise ValueError(f"method {name!r}: choose from {', '.join(METHODS)}")
