"""Trackers people use today, behind our tracker's interface, so our association, prediction and
collision stages can run on their tracks (``vtwin eval --method norfair|bytetrack|ocsort``).

* ``norfair`` (Tryolabs): points tracked with its Kalman filter, matched by Euclidean distance
  on the ground plane (gate ``d_trk`` metres, as ours).
* ``trackers`` (Roboflow): ByteTrack and OC-SORT. They match boxes by IoU, so each fused ground
  point becomes a ``box_m`` x ``box_m`` square on the ground plane (metres, a car's footprint);
  the score is 1 (every fused point is a confident detection).

Every peer gets the same settings where they have one: coasting for ``max_missed_s``, confirmed
after ``min_hits`` detections. Velocity, which our predictor needs and the peers do not all
expose, is the least-squares slope of each track's reported positions over the last
``velocity_window_s`` (the same estimator for every peer). The packages are optional (they pin
numpy < 2 or opencv-python, which clash with ours: see README, "Peers"); constructing a peer
without them raises an ImportError naming the install command.
"""

from __future__ import annotations

from collections import deque
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from vtwin.common.tracking import TrackerConfig, TrackSnapshot

__all__ = ["PEERS", "NorfairPeer", "PeerTracker", "TrackersPeer", "VelocityEstimate", "make_peer"]

PEERS = ("norfair", "bytetrack", "ocsort")
INSTALL = "pip install --no-deps -r requirements-peers.txt (see README, Peers)"


class PeerTracker(Protocol):
    """What :class:`vtwin.common.pipeline.SitePipeline` needs of a tracker."""

    def update(self, t: float, centroids: ArrayLike) -> TrackSnapshot: ...


class VelocityEstimate:
    """Per track id, the least-squares velocity of its positions over a sliding window."""

    def __init__(self, window_s: float = 0.5) -> None:
        self.window_s = window_s
        self._hist: dict[int, deque[tuple[float, float, float]]] = {}

    def update(self, t: float, ids: np.ndarray, xy: np.ndarray) -> np.ndarray:
        out = np.zeros((len(ids), 2))
        for k, (i, p) in enumerate(zip(ids.tolist(), xy, strict=True)):
            h = self._hist.setdefault(int(i), deque())
            h.append((t, float(p[0]), float(p[1])))
            while h and t - h[0][0] > self.window_s + 1e-9:
                h.popleft()
            if len(h) >= 2:
                a = np.asarray(h)
                dt = a[:, 0] - a[:, 0].mean()
                den = float(dt @ dt)
                if den > 0:
                    out[k] = (dt @ (a[:, 1:] - a[:, 1:].mean(axis=0))) / den
        live = set(ids.tolist())
        for i in [i for i in self._hist if i not in live]:
            del self._hist[i]
        return out


def _snapshot(
    t: float,
    ids: list[int],
    xy: list[Any],
    det: list[int],
    last_hit: dict[int, float],
    vel: VelocityEstimate,
) -> TrackSnapshot:
    n = len(ids)
    a_ids = np.asarray(ids, dtype=np.int64)
    a_xy = np.asarray(xy, dtype=np.float64).reshape(n, 2)
    return TrackSnapshot(
        ids=a_ids,
        xy=a_xy,
        velocity=vel.update(t, a_ids, a_xy),
        confirmed=np.ones(n, dtype=bool),
        det=np.asarray(det, dtype=np.int64),
        last_hit=np.asarray([last_hit[i] for i in ids], dtype=np.float64),
    )


class NorfairPeer:
    """norfair's ``Tracker`` on ground-plane points."""

    def __init__(self, fps: float, config: TrackerConfig | None = None, window_s: float = 0.5):
        try:
            import norfair
        except ImportError as e:
            raise ImportError(f"--method norfair needs the norfair package: {INSTALL}") from e
        cfg = config or TrackerConfig()
        coast = max(1, int(round(cfg.max_missed_s * fps)))
        self._norfair = norfair
        self.tracker = norfair.Tracker(
            distance_function="euclidean",
            distance_threshold=cfg.d_trk,
            hit_counter_max=coast,
            initialization_delay=max(0, min(cfg.min_hits - 1, coast - 1)),
        )
        self._vel = VelocityEstimate(window_s)
        self._last_hit: dict[int, float] = {}

    def update(self, t: float, centroids: ArrayLike) -> TrackSnapshot:
        pts = np.asarray(centroids, dtype=np.float64).reshape(-1, 2)
        dets = [self._norfair.Detection(points=p[None, :], data=k) for k, p in enumerate(pts)]
        objs = self.tracker.update(detections=dets)
        this = {id(d) for d in dets}
        ids, xy, det = [], [], []
        for o in objs:
            if o.id is None:
                continue
            hit = o.last_detection is not None and id(o.last_detection) in this
            if hit:
                self._last_hit[o.id] = t
            self._last_hit.setdefault(o.id, t)
            ids.append(int(o.id))
            xy.append(np.asarray(o.estimate, dtype=np.float64)[0, :2])
            det.append(int(o.last_detection.data) if hit else -1)
        return _snapshot(t, ids, xy, det, self._last_hit, self._vel)


class TrackersPeer:
    """Roboflow ``trackers``' ByteTrack or OC-SORT on ground-plane squares."""

    def __init__(
        self,
        kind: str,
        fps: float,
        config: TrackerConfig | None = None,
        box_m: float = 4.0,
        window_s: float = 0.5,
    ) -> None:
        try:
            import supervision as sv
            from trackers import ByteTrackTracker, OCSORTTracker
        except ImportError as e:
            raise ImportError(f"--method {kind} needs the trackers package: {INSTALL}") from e
        cfg = config or TrackerConfig()
        # Their lost-track buffer is counted in 30 fps frames.
        buffer = max(1, int(round(cfg.max_missed_s * 30.0)))
        if kind == "bytetrack":
            self.tracker: Any = ByteTrackTracker(
                lost_track_buffer=buffer, frame_rate=fps, minimum_consecutive_frames=cfg.min_hits
            )
        elif kind == "ocsort":
            self.tracker = OCSORTTracker(
                lost_track_buffer=buffer, frame_rate=fps, minimum_consecutive_frames=cfg.min_hits
            )
        else:
            raise ValueError(f"unknown trackers peer {kind!r}; use bytetrack or ocsort")
        self._sv = sv
        self.half = box_m / 2.0
        self._vel = VelocityEstimate(window_s)
        self._last_hit: dict[int, float] = {}

    def update(self, t: float, centroids: ArrayLike) -> TrackSnapshot:
        pts = np.asarray(centroids, dtype=np.float64).reshape(-1, 2)
        n = len(pts)
        dets = self._sv.Detections(
            xyxy=np.column_stack([pts - self.half, pts + self.half]).reshape(n, 4),
            confidence=np.ones(n),
            class_id=np.zeros(n, dtype=int),
            data={"det": np.arange(n)},
        )
        out = self.tracker.update(dets)
        ids, xy, det = [], [], []
        tid = np.asarray(out.tracker_id if out.tracker_id is not None else [], dtype=np.int64)
        for k in np.flatnonzero(tid >= 0):
            i = int(tid[k])
            self._last_hit[i] = t
            box = np.asarray(out.xyxy[k], dtype=np.float64)
            ids.append(i)
            xy.append((box[:2] + box[2:]) / 2.0)
            det.append(int(out.data["det"][k]))
        return _snapshot(t, ids, xy, det, self._last_hit, self._vel)


def make_peer(name: str, fps: float, config: TrackerConfig | None = None) -> PeerTracker:
    """A peer tracker by name (one of :data:`PEERS`)."""
    if name == "norfair":
        return NorfairPeer(fps, config)
    if name in ("bytetrack", "ocsort"):
        return TrackersPeer(name, fps, config)
    raise ValueError(f"unknown peer tracker {name!r}; use one of {', '.join(PEERS)}")
