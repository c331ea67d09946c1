"""vtwin's pure algorithm library: numpy and scipy only, no I/O beyond explicit load/save."""

from __future__ import annotations

from common.collision import CollisionConfig, CollisionRisk, assess_collisions
from common.paths import Association, PathMap, PathMapError, RoutePath, build_path
from common.prediction import AssociationHistory, PredictionConfig, Predictions, Predictor
from common.site import SiteConfig, SiteConfigError, Thresholds
from common.tracking import Track, Tracker, TrackerConfig, TrackSnapshot

__all__ = [
    "Association",
    "AssociationHistory",
    "CollisionConfig",
    "CollisionRisk",
    "PathMap",
    "PathMapError",
    "PredictionConfig",
    "Predictions",
    "Predictor",
    "RoutePath",
    "SiteConfig",
    "SiteConfigError",
    "Thresholds",
    "Track",
    "TrackSnapshot",
    "Tracker",
    "TrackerConfig",
    "assess_collisions",
    "build_path",
]
