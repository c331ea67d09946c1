"""Multi-object tracking of ground-plane centroids (the improved Alg. 3 we ship by default).

Differences from the paper's greedy tracker (kept as written in :mod:`vtwin.common.reference`):

* global assignment (Hungarian, :func:`scipy.optimize.linear_sum_assignment`) with a gate of
  ``d_trk`` metres, so two detections never claim the same track;
* a constant-velocity Kalman filter per track (batched over all tracks), so a track coasts
  through missed frames for up to ``max_missed_s`` without changing its ID; after a gap with
  no frames at all (every camera down, the tracker fed again after a pause) a track unseen for
  longer than that, a frame's interval aside, is gone before the new frame's detections are
  matched: it cannot catch a vehicle that arrives where it was left;
* IDs are never reused (a recycled ID would splice two vehicles' histories together);
* a track is confirmed only after ``min_hits`` hits, and a tentative track that misses a frame
  is dropped, so one false detection spawns nothing;
* per-track history is bounded (``history_len``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from vtwin.common.clock import TIME_SLACK_S

__all__ = ["Track", "Tracker", "TrackerConfig", "TrackSnapshot"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
_H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings.

    Attributes:
        d_trk: association gate, metres between predicted position and detection.
        max_missed_s: how long a confirmed track coasts without detections, seconds.
        min_hits: hits before a track is confirmed (reported).
        history_len: positions kept per track.
        accel_sigma: process noise, m/s^2 (how hard vehicles may accelerate or turn).
        meas_sigma: measurement noise, metres. 0.45: a fused point errs by about 1 m along
            its camera's ray and jumps by up to 2 m as the cameras that see a vehicle change;
            at 0.3 a track followed such a jump and the forecast read it as speed. Measured
            on the seed 41 tuning suites (docs/risk.md, "Rear-end rule"): the video's
            false-alarm scenarios 0.25 at 0.3, 0.10 at 0.45, 0.15 at 0.6 and 1.0 (IDF1 0.921,
            0.917, 0.910, 0.873); the truth suite's 0.14, 0.14, 0.12.
        init_speed_sigma: spread of a new track's unknown velocity, m/s.
        dup_length: two confirmed tracks less than this apart along their direction of travel
            (m) and less than ``dup_width`` apart across it, moving alike (within ``dup_speed``
            m/s), for ``dup_ticks`` ticks in a row are one vehicle: the younger is dropped.
            Real moving vehicles are not that close (a follower keeps a car length plus a gap:
            6.5 m centre to centre in SUMO at a standstill, more when moving);
            overlapping cameras that project one vehicle to points further apart than
            fusion's gate (:class:`vtwin.common.fusion.FusionConfig`) otherwise leave a twin
            track that "collides" with it.
        dup_width: see ``dup_length``, m.
        dup_speed: see ``dup_length``, m/s.
        dup_ticks: see ``dup_length``; 0 turns duplicate handling off (this rule and the
            ``spawn_length`` one).
        spawn_length: no track starts on a detection less than this along a confirmed moving
            track's travel from it (m) and less than ``spawn_width`` across it (a circle of
            ``spawn_width`` round a standing one): that is the vehicle seen twice, a twin that
            would otherwise follow it a few metres ahead or behind. Larger than
            ``dup_length``, since a twin is born where the two views' errors put it, before
            the duplicate rule can compare velocities. Measured on the tuning suites' video
            (docs/risk.md, "Where no track starts"): the twins were born 3.3-8.1 m from their
            vehicle, the real pairs warned 9.9 m or more apart.
        spawn_width: see ``spawn_length``, m; less than a lane (3.2 m), so a vehicle in the
            next lane still gets its track.
    """

    d_trk: float = 3.0
    max_missed_s: float = 0.5
    min_hits: int = 3
    history_len: int = 64
    accel_sigma: float = 3.0
    meas_sigma: float = 0.45
    init_speed_sigma: float = 8.0
    dup_length: float = 6.0
    dup_width: float = 1.8
    dup_speed: float = 3.0
    dup_ticks: int = 4
    spawn_length: float = 8.5
    spawn_width: float = 2.5

    def __post_init__(self) -> None:
        for name in ("d_trk", "accel_sigma", "meas_sigma", "init_speed_sigma"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if self.max_missed_s < 0:
            raise ValueError(f"max_missed_s must be >= 0, got {self.max_missed_s!r}")
        if self.min_hits < 1:
            raise ValueError(f"min_hits must be >= 1, got {self.min_hits!r}")
        if self.history_len < 2:
            raise ValueError(f"history_len must be >= 2, got {self.history_len!r}")
        for name in ("dup_length", "dup_width", "dup_speed", "spawn_length", "spawn_width"):
            value = getattr(self, name)
            if not 0 <= value < np.inf:
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")


@dataclass(frozen=True)
class Track:
    """One vehicle's track as reported to the rest of the pipeline."""

    id: int
    xy: tuple[float, float]
    velocity: tuple[float, float]
    t_last: float
    hits: int
    confirmed: bool
    history: tuple[tuple[float, float, float], ...] = field(default_factory=tuple)

    @property
    def speed(self) -> float:
        """m/s."""
        return float(np.hypot(*self.velocity))

    @property
    def heading(self) -> float:
        """Direction of motion, radians counter-clockwise from +x."""
        return float(np.arctan2(self.velocity[1], self.velocity[0]))


@dataclass(frozen=True)
class TrackSnapshot:
    """All live tracks after an update, struct of arrays.

    Attributes:
        ids: ``(T,) int64``.
        xy: ``(T, 2) float64`` filtered positions, metres.
        velocity: ``(T, 2) float64`` m/s.
        confirmed: ``(T,) bool``.
        det: ``(T,) int64`` index of the detection that updated the track this frame, -1 if none.
        last_hit: ``(T,) float64`` capture time of the track's latest detection, seconds.
    """

    ids: IntArray
    xy: FloatArray
    velocity: FloatArray
    confirmed: NDArray[np.bool_]
    det: IntArray
    last_hit: FloatArray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        n = len(self.ids)
        if len(self.last_hit) != n:
            object.__setattr__(self, "last_hit", np.zeros(n))
        for name, shape in (
            ("xy", (n, 2)),
            ("velocity", (n, 2)),
            ("confirmed", (n,)),
            ("det", (n,)),
        ):
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"TrackSnapshot.{name} has shape {got}, expected {shape}")

    def __len__(self) -> int:
        return len(self.ids)


class Tracker:
    """Kalman + Hungarian tracker over ground-plane centroids; call :meth:`update` per frame."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self._x = np.zeros((0, 4))
        self._p = np.zeros((0, 4, 4))
        self._ids = np.zeros(0, dtype=np.int64)
        self._hits = np.zeros(0, dtype=np.int64)
        self._t_hit = np.zeros(0)
        self._history: dict[int, deque[tuple[float, float, float]]] = {}
        self._next_id = 1
        self._t: float | None = None
        self._intervals: deque[float] = deque(maxlen=9)  # the last updates' intervals, s
        self._dup_count: dict[tuple[int, int], int] = {}

    @property
    def time(self) -> float | None:
        """Time of the last update, seconds."""
        return self._t

    def update(self, t: float, centroids: ArrayLike) -> TrackSnapshot:
        """Advance all tracks to time ``t`` and fold in this frame's detections.

        Args:
            t: capture time, seconds; must not go backwards.
            centroids: ``(M, 2)`` ground-plane detections, metres.

        Returns:
            The live tracks (confirmed and tentative) after the update.
        """
        cfg = self.config
        z = np.asarray(centroids, dtype=np.float64).reshape(-1, 2)
        z = z[np.all(np.isfinite(z), axis=1)]
        if self._t is not None and t < self._t:
            raise ValueError(f"time went backwards: {t!r} < {self._t!r}")
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        if len(self._ids) and self._intervals:
            # Unseen for longer than coasting allows, beyond one frame's interval (the median
            # of the last few, so a gap does not stretch the next one's): a gap in the
            # frames, whose tracks ticks in it would have dropped.
            frame_s = float(np.median(self._intervals))
            self._select(t - self._t_hit <= cfg.max_missed_s + frame_s + TIME_SLACK_S)
        if dt > 0:
            self._intervals.append(dt)
        self._predict(dt)

        n_trk = len(self._ids)
        det_of = np.full(n_trk, -1, dtype=np.int64)
        if n_trk and len(z):
            d = np.hypot(*(self._x[:, None, :2] - z[None, :, :]).transpose(2, 0, 1))
            big = 1e6
            rows, cols = linear_sum_assignment(np.where(d <= cfg.d_trk, d, big))
            ok = d[rows, cols] <= cfg.d_trk
            rows, cols = rows[ok], cols[ok]
            det_of[rows] = cols
            self._correct(rows, z[cols])
            self._hits[rows] += 1
            self._t_hit[rows] = t
        matched = det_of >= 0

        # Tentative tracks die on their first miss; confirmed ones coast up to max_missed_s.
        confirmed = self._hits >= cfg.min_hits
        keep = matched | (confirmed & (t - self._t_hit <= cfg.max_missed_s + TIME_SLACK_S))
        keep &= ~self._duplicates(confirmed)
        self._select(keep)
        det_of = det_of[keep]

        used = np.zeros(len(z), dtype=bool)
        used[det_of[det_of >= 0]] = True
        # A detection inside a confirmed track's footprint is that vehicle seen twice, not a
        # new vehicle: starting a track on it would only make a twin to remove later.
        used |= self._inside_footprints(z)
        new = np.flatnonzero(~used)
        if len(new):
            self._spawn(t, z[new])
            det_of = np.concatenate([det_of, new])

        for k, tid in enumerate(self._ids):
            if det_of[k] >= 0:
                hist = self._history.setdefault(int(tid), deque(maxlen=cfg.history_len))
                hist.append((t, float(self._x[k, 0]), float(self._x[k, 1])))
        return TrackSnapshot(
            ids=self._ids.copy(),
            xy=self._x[:, :2].copy(),
            velocity=self._x[:, 2:].copy(),
            confirmed=self._hits >= cfg.min_hits,
            det=det_of,
            last_hit=self._t_hit.copy(),
        )

    def tracks(self, confirmed_only: bool = True) -> list[Track]:
        """The live tracks as :class:`Track` objects."""
        out = []
        for k, tid in enumerate(self._ids):
            conf = bool(self._hits[k] >= self.config.min_hits)
            if confirmed_only and not conf:
                continue
            out.append(
                Track(
                    id=int(tid),
                    xy=(float(self._x[k, 0]), float(self._x[k, 1])),
                    velocity=(float(self._x[k, 2]), float(self._x[k, 3])),
                    t_last=float(self._t_hit[k]),
                    hits=int(self._hits[k]),
                    confirmed=conf,
                    history=tuple(self._history.get(int(tid), ())),
                )
            )
        return out

    def _inside_footprints(self, z: FloatArray) -> NDArray[np.bool_]:
        cfg = self.config
        conf = self._hits >= cfg.min_hits
        if cfg.dup_ticks <= 0 or not conf.any() or not len(z):
            return np.zeros(len(z), dtype=bool)
        xy, v = self._x[conf, :2], self._x[conf, 2:]
        speed = np.hypot(v[:, 0], v[:, 1])
        u = np.where(speed[:, None] > 0.5, v / np.maximum(speed, 1e-9)[:, None], 0.0)
        rel = z[:, None, :] - xy[None, :, :]  # (M, T, 2)
        along = np.abs(np.einsum("mtk,tk->mt", rel, u))
        across = np.abs(rel[..., 0] * u[None, :, 1] - rel[..., 1] * u[None, :, 0])
        dist = np.hypot(rel[..., 0], rel[..., 1])
        inside = np.where(
            speed[None, :] > 0.5,
            (along < cfg.spawn_length) & (across < cfg.spawn_width),
            dist < cfg.spawn_width,
        )
        return np.asarray(inside.any(axis=1), dtype=bool)

    def _duplicates(self, confirmed: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Tracks that have shadowed an older confirmed track for ``dup_ticks`` ticks."""
        cfg = self.config
        drop = np.zeros(len(self._ids), dtype=bool)
        if cfg.dup_ticks <= 0 or confirmed.sum() < 2:
            self._dup_count.clear()
            return drop
        idx = np.flatnonzero(confirmed)
        xy, v = self._x[idx, :2], self._x[idx, 2:]
        rel = xy[None, :, :] - xy[:, None, :]  # (n, n, 2)
        dv = np.hypot(v[:, None, 0] - v[None, :, 0], v[:, None, 1] - v[None, :, 1])
        vm = (v[:, None, :] + v[None, :, :]) / 2
        speed = np.hypot(vm[..., 0], vm[..., 1])
        u = np.where(speed[..., None] > 0.5, vm / np.maximum(speed, 1e-9)[..., None], 0.0)
        along = np.abs(np.einsum("ijk,ijk->ij", rel, u))
        across = np.abs(rel[..., 0] * u[..., 1] - rel[..., 1] * u[..., 0])
        # Standing still, direction is unknown: fall back to a circle of the width.
        dist = np.hypot(rel[..., 0], rel[..., 1])
        overlap = np.where(
            speed > 0.5, (along < cfg.dup_length) & (across < cfg.dup_width), dist < cfg.dup_width
        )
        close = np.triu(overlap & (dv < cfg.dup_speed), k=1)
        counts: dict[tuple[int, int], int] = {}
        for i, j in zip(*np.nonzero(close), strict=True):
            a, b = int(self._ids[idx[i]]), int(self._ids[idx[j]])
            key = (min(a, b), max(a, b))
            counts[key] = self._dup_count.get(key, 0) + 1
            if counts[key] >= cfg.dup_ticks:
                drop[idx[j] if b > a else idx[i]] = True  # ids grow: the larger is younger
        self._dup_count = counts
        return drop

    # ---- Kalman filter, batched over tracks ----------------------------------------------------

    def _predict(self, dt: float) -> None:
        if not len(self._ids) or dt <= 0:
            return
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        q1 = self.config.accel_sigma**2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        q = np.zeros((4, 4))
        q[np.ix_([0, 2], [0, 2])] = q1
        q[np.ix_([1, 3], [1, 3])] = q1
        self._x = self._x @ f.T
        self._p = f @ self._p @ f.T + q

    def _correct(self, rows: IntArray, z: FloatArray) -> None:
        p = self._p[rows]
        r = np.eye(2) * self.config.meas_sigma**2
        s = _H @ p @ _H.T + r
        k = p @ _H.T @ np.linalg.inv(s)
        innov = z - self._x[rows, :2]
        self._x[rows] += np.einsum("nij,nj->ni", k, innov)
        self._p[rows] = (np.eye(4) - k @ _H) @ p

    def _spawn(self, t: float, z: FloatArray) -> None:
        n = len(z)
        cfg = self.config
        x = np.zeros((n, 4))
        x[:, :2] = z
        p = np.zeros((n, 4, 4))
        p[:, 0, 0] = p[:, 1, 1] = cfg.meas_sigma**2
        p[:, 2, 2] = p[:, 3, 3] = cfg.init_speed_sigma**2
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._next_id += n
        self._x = np.vstack([self._x, x])
        self._p = np.concatenate([self._p, p])
        self._ids = np.concatenate([self._ids, ids])
        self._hits = np.concatenate([self._hits, np.ones(n, dtype=np.int64)])
        self._t_hit = np.concatenate([self._t_hit, np.full(n, t)])

    def _select(self, keep: NDArray[np.bool_]) -> None:
        """Keep the tracks where ``keep``; the others' histories go with them."""
        for tid in self._ids[~keep]:
            self._history.pop(int(tid), None)
        self._x = self._x[keep]
        self._p = self._p[keep]
        self._ids = self._ids[keep]
        self._hits = self._hits[keep]
        self._t_hit = self._t_hit[keep]
