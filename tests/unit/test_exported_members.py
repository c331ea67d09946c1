"""The public API of common/ is pinned: a change here is a deliberate API change."""

from __future__ import annotations

import importlib

import pytest

EXPECTED = {
    "vtwin.common": [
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
    ],
    "vtwin.common.alignment": [
        "AlignConfig",
        "FrameAligner",
        "FrameRates",
        "Tick",
    ],
    "vtwin.common.calibration": [
        "Calibration",
        "CalibrationError",
        "GroundFrame",
        "calibrate",
    ],
    "vtwin.common.collision": [
        "CollisionConfig",
        "CollisionRisk",
        "Combinations",
        "assess_collisions",
        "colliding_combinations",
        "risks_of",
        "time_band",
        "time_to_collision",
        "ttc_risks",
    ],
    "vtwin.common.detection": [
        "COCO_VEHICLE_CLASSES",
        "Detections",
        "Detector",
        "DetectorConfig",
        "DetectorError",
        "Letterbox",
        "decode",
        "letterbox",
        "nms",
    ],
    "vtwin.common.evaluation": [
        "CollisionOutcome",
        "DetectionScorer",
        "TrackingScorer",
        "assign_frame",
        "average_precision",
        "box_iou",
        "min_time_to_collision",
        "post_encroachment",
        "summarise_collisions",
        "sweep_thresholds",
    ],
    "vtwin.common.fusion": [
        "CameraView",
        "FusionConfig",
        "ground_observations",
        "merge_observations",
    ],
    "vtwin.common.geometry": [
        "PinholeCamera",
        "apply_homography",
        "as_points",
        "box_ground_points",
        "box_ground_rays",
        "boxes_cut_at_bottom",
        "boxes_truncated",
        "camera_centre",
        "cumulative_arc_length",
        "cut_box_ground_rays",
        "fit_homography",
        "point_at_arc",
        "polyline_length",
        "resample_polyline",
        "tangent_at_arc",
    ],
    "vtwin.common.messages": [
        "CollisionMessage",
        "DetectionsMessage",
        "HypothesisMessage",
        "MAX_BOXES",
        "MAX_FUTURE",
        "MAX_HYPS",
        "MAX_TRACKS",
        "MessageError",
        "SignalMessage",
        "StatusMessage",
        "TrackMessage",
        "TracksMessage",
        "WIRE_VERSION",
        "decode_collision",
        "decode_detections",
        "decode_signal",
        "decode_status",
        "decode_tracks",
        "encode",
    ],
    "vtwin.common.paths": [
        "PATHS_FORMAT",
        "PATHS_VERSION",
        "Association",
        "PathMap",
        "PathMapError",
        "RoutePath",
        "build_path",
    ],
    "vtwin.common.peers": [
        "NorfairPeer",
        "PEERS",
        "PeerTracker",
        "TrackersPeer",
        "VelocityEstimate",
        "make_peer",
    ],
    "vtwin.common.pipeline": [
        "CollisionStage",
        "FusionStage",
        "SitePipeline",
        "TickResult",
        "camera_views",
        "predictions_from_tracks",
        "tick_from_messages",
        "tracks_message",
    ],
    "vtwin.common.prediction": [
        "AssociationHistory",
        "PredictionConfig",
        "Predictions",
        "Predictor",
        "travel",
    ],
    "vtwin.common.reference": [
        "ReferencePipeline",
        "ReferenceTracker",
        "associate_linear",
        "associate_reference",
        "build_reference_trees",
        "collision_reference",
        "downsample_reference",
        "predict_reference",
    ],
    "vtwin.common.risk": [
        "AlarmRule",
        "RiskConfig",
        "RiskModel",
        "TwinPairs",
        "p_goes",
        "rear_end_risks",
        "same_way_weights",
    ],
    "vtwin.common.rules": [
        "CONFLICT_KINDS",
        "PathConflict",
        "PathLink",
        "RulesError",
        "SiteRules",
    ],
    "vtwin.common.routes": [
        "LearnedRoutes",
        "RouteLearnConfig",
        "distances_to",
        "learn_routes",
        "track_distance",
    ],
    "vtwin.common.site": [
        "DEFAULT_FPS",
        "CameraConfig",
        "CameraPose",
        "GroundConfig",
        "Intrinsics",
        "SiteConfig",
        "SiteConfigError",
        "Thresholds",
        "ZoneConfig",
    ],
    "vtwin.common.tracking": [
        "Track",
        "Tracker",
        "TrackerConfig",
        "TrackSnapshot",
    ],
}


@pytest.mark.parametrize("module", sorted(EXPECTED))
def test_public_api_is_pinned(module: str) -> None:
    mod = importlib.import_module(module)
    assert sorted(mod.__all__) == sorted(EXPECTED[module])
    for name in mod.__all__:
        assert hasattr(mod, name), f"{module}.{name} is exported but missing"


ALLOWED_IN_COMMON = {
    "__future__",
    "collections",
    "dataclasses",
    "itertools",
    "json",
    "math",
    "pathlib",
    "time",
    "types",
    "typing",
    "numpy",
    "scipy",
    "msgpack",
    "yaml",
    "vtwin.common",
}


def test_common_imports_only_pure_libraries() -> None:
    """common/ stays pure: no Zenoh, OpenCV, onnxruntime, processes or sockets.

    Exceptions: common/detection.py holds the onnxruntime session and letterboxes with OpenCV
    (its decode and NMS are pure numpy); and common/peers.py wraps the optional peer trackers
    (pure tracking code, no I/O). Of vtwin itself, only vtwin.common."""
    import ast
    from pathlib import Path

    for file in (Path(__file__).parents[2] / "common").glob("*.py"):
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.Import):
                modules = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                modules = [node.module]
            else:
                continue
            names = {
                "vtwin.common" if m.startswith("vtwin.common.") else m.split(".")[0]
                for m in modules
            }
            allowed = ALLOWED_IN_COMMON | {
                "detection.py": {"cv2", "onnxruntime", "ast"},
                "peers.py": {"norfair", "trackers", "supervision"},
            }.get(file.name, set())
            assert names <= allowed, f"{file.name} imports {names - allowed}"
