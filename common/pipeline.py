"""The per-tick chain tracker -> association -> prediction -> collision, in process.

Services run the same stages in separate processes; evaluation, the demo and benchmarks run
them here, so every path through vtwin shares one implementation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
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
        snap = self.tracker.update(t, centroids)
        live = snap.confirmed
        pred = self.predictor.predict(t, snap.ids[live], snap.xy[live], snap.velocity[live])
        risks = assess_collisions(pred, self.collision)
        return TickResult(t=t, tracks=snap, predictions=pred, risks=risks)

    @property
    def horizon_s(self) -> float:
        """Prediction horizon, seconds."""
        return float(self.predictor.config.horizon_s)

    def future_times(self) -> np.ndarray:
        """Seconds ahead of each future point."""
        return self.predictor.config.future_times()
