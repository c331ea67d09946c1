"""vtwin's algorithm library: the paper's Algorithms 1-5 as we run them, the stages the services,
the evaluation and replay share, and the wire contracts.

No bus, no processes and no I/O beyond explicit ``load``/``save`` of site, path-map and model
files. Imports numpy and scipy throughout, PyYAML for site files and msgpack for messages; OpenCV
and onnxruntime only in :mod:`vtwin.common.detection` (the detector), and the peer trackers
only in :mod:`vtwin.common.peers`, when one is asked for.
"""

from __future__ import annotations

from vtwin.common.collision import CollisionConfig, CollisionRisk, assess_collisions
from vtwin.common.paths import Association, PathMap, PathMapError, RoutePath, build_path
from vtwin.common.prediction import AssociationHistory, PredictionConfig, Predictions, Predictor
from vtwin.common.site import SiteConfig, SiteConfigError, Thresholds
from vtwin.common.tracking import Track, Tracker, TrackerConfig, TrackSnapshot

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
