"""The per-tick chain tracker -> association -> prediction -> collision, in process.

Services run the same stages in separate processes; evaluation, the demo and benchmarks run
them here, so every path through vtwin shares one implementation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from numpy.typing import ArrayLike

from common.collision import CollisionConfig, CollisionRisk, assess_collisions
from common.paths import PathMap
from common.prediction import PredictionConfig, Predictions, Predictor
from common.tracking import Tracker, TrackerConfig, TrackSnapshot

__all__ = ["SitePipeline", "TickResult"]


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
    ) -> None:
        self.tracker = Tracker(tracker)
        self.predictor = Predictor(path_map, prediction)
        self.collision = collision or CollisionConfig()

    def step(self, t: float, centroids: ArrayLike) -> TickResult:
        """One tick on this frame's ground-plane centroids ``(M, 2)`` metres."""
        t0 = time.perf_counter()
        snap = self.tracker.update(t, centroids)
        t1 = time.perf_counter()
        # Only tracks detected lately are predicted (see PredictionConfig.max_coast_s).
        live = snap.confirmed & (t - snap.last_hit <= self.predictor.config.max_coast_s + 1e-9)
        pred = self.predictor.predict(t, snap.ids[live], snap.xy[live], snap.velocity[live])
        t2 = time.perf_counter()
        risks = assess_collisions(pred, self.collision)
        t3 = time.perf_counter()
        stage_ms = {
            "tracking": (t1 - t0) * 1e3,
            "association_prediction": (t2 - t1) * 1e3,
            "collision": (t3 - t2) * 1e3,
        }
        return TickResult(t=t, tracks=snap, predictions=pred, risks=risks, stage_ms=stage_ms)
