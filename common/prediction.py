"""Future positions in path-index space (Alg. 4), vectorised over all tracks and paths.

Every tick, each live track's position is associated with the paths within ``d_path``
(Alg. 2) and the arc length along each of them is recorded in an :class:`AssociationHistory`.
:class:`Predictor` then, for all tracks at once:

1. downsamples the history to ``history_l`` samples taken every ``history_k`` ticks, newest
   first (the paper's ``Downsample(H; L, K)``);
2. keeps the paths associated in every retained sample (the consistent set); when that is empty
   (the vehicle just entered a path absent from its older history) it falls back to the newest
   sample's paths instead of predicting nothing;
3. estimates speed along each path in m/s, as the least-squares slope of arc length over capture
   time (the paper averages index steps; index speed per frame fluctuates on turns and with
   frame timing);
4. places ``n_future`` points at fixed time steps ``horizon_s * n / n_future`` ahead.

Intended differences from :func:`vtwin.common.reference.predict_reference`: m/s and seconds
instead of index steps per history step; a hypothesis on which the vehicle moves backwards
faster than ``reverse_tol`` m/s, or along which it has come back ``reverse_m`` in all, is
dropped (it is the opposite lane of a two-way road; vehicles here do not reverse, and one that
stops keeps the way it came), and small negative speeds are clamped to 0; with ``accel_ticks`` the
forecast also follows the acceleration the longer history shows (:func:`travel`), where the
paper keeps the speed constant."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import gaussian_filter1d

from vtwin.common.clock import TIME_SLACK_S
from vtwin.common.paths import Association, PathMap

__all__ = ["AssociationHistory", "PredictionConfig", "Predictions", "Predictor", "travel"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
CURVE_SMOOTH_M = 4.0  # heading smoothing for curve speeds, metres of arc
CURVE_EDGE_M = 8.0  # path ends where curve speeds are not trusted, metres
CONTINUES_M = 1.5  # a path passing this close to another's end continues it, metres
TRAIL_STEP_M = 0.5  # a track's trail (arrival_m, heading_m) keeps positions this far apart, m
TRAIL_SLOTS = 80  # ... and this many of them (40 m of travel at least)
TRAIL_REACH_M = (TRAIL_SLOTS - 1) * TRAIL_STEP_M  # the longest way back a trail surely reaches


@dataclass(frozen=True)
class PredictionConfig:
    """Association and prediction settings (paper symbols in brackets).

    Attributes:
        d_path: association radius [D_path], metres.
        history_l: retained history samples [L].
        history_k: ticks between retained samples [K].
        horizon_s: prediction horizon [T], seconds.
        n_future: future points per hypothesis [N].
        reverse_tol: a hypothesis whose speed is below ``-reverse_tol`` m/s is dropped.
        reverse_m: a hypothesis along whose path the track has gone back more than this many
            metres in all (its net travel along the path since it joined it) is dropped, when
            the track stands as when it moves: a stopped vehicle keeps the way it came. Without
            it, a bus standing at a stop line, its ground point a lane off (its box is deeper
            than a car's), came back on the opposite lane's paths once its speed fell under
            ``reverse_tol``, and stood "ahead" of every car driving the other way there (seed
            41 tuning truth suite: 8 of its 9 rear-end false alarms between ordinary drivers).
            A standing vehicle's point jitters by a metre or so, which its speed over half a
            second reads as more than ``reverse_tol``; its net travel does not. None: off.
        max_coast_s: a track whose latest detection is older than this is not predicted: it
            coasts on its last velocity, and a stale track left behind when another track took
            over its detections "collided" with that one (measured on the twin).
        weight_sigma: hypotheses are weighted by how closely the vehicle followed each path
            over the retained history (``evidence_s``: its whole life),
            ``exp(-mean(d^2) / (2 sigma^2))`` with ``d`` the association distance (m),
            normalised per vehicle; None weighs them all alike (the
            paper). Where paths share geometry (an approach before the split) the weights are
            equal, so both agree there.
        min_age: ticks a track must have been recorded before it is predicted (default: the
            whole downsampling window). A track three frames old has no usable speed yet: at
            scenario start its slope over two or three noisy points predicted crashes between
            vehicles 20 m apart driving the same way.
        accel_ticks: ticks of history (at least ``span``) over which each hypothesis's
            acceleration along its path is fitted (least squares, arc length quadratic in
            time); the forecast then brakes or speeds up at that rate, a braking vehicle
            stopping where its speed reaches 0. 0 forecasts at constant speed (the paper). A
            constant-speed forecast sends a driver slowing to yield into the vehicle it yields
            to (measured: docs/design.md, "Prediction").
        max_decel, max_accel: the fitted acceleration is clipped to ``[-max_decel, max_accel]``
            m/s^2; speeding up lasts at most ``horizon_s / 2``.
        turn_lateral: lateral acceleration (m/s^2) a driver takes a path's curves at: each
            point's curve speed is ``sqrt(turn_lateral / curvature)``. None turns the
            speed-profile cue off.
        turn_slack, turn_sigma: the speed-profile cue of the route posterior. A hypothesis
            whose curves ahead (within the horizon) the vehicle could only take by braking
            harder than it does by more than ``turn_slack`` m/s^2 is unlikely: its weight is
            multiplied by ``exp(-(excess / turn_sigma)^2 / 2)``, floored at ``weight_floor``
            (a car at 16 m/s ten metres before a junction is not turning left).
        brake_slack, brake_sigma: the same cue the other way round. A vehicle braking harder
            than its path's curves ahead ask, by more than ``brake_slack`` m/s^2, is less
            likely on that path than on one whose curves explain it: the weight is multiplied
            by ``exp(-(unexplained / brake_sigma)^2 / 2)`` (a car slowing hard before a
            junction is turning, or stopping; a stop leaves every path unexplained, so the
            weight moves only by what each path's curves explain). None turns it off.
        cue_s: the speed-profile cue's memory. Not None: the cue's log factor
            ``-(z_curve^2 + z_brake^2) / 2`` of each hypothesis is smoothed over the ticks
            (exponentially, each tick moving it ``dt / cue_s`` of the way to this tick's), so
            one tick's braking estimate, noisy on video, cannot swing a vehicle's route weights
            from one path to another and back; a hypothesis new to a track starts at its
            tick's factor. None: this tick's factor alone.
        cue_se: how much the speed-profile cue trusts the braking it is given. Not None: the
            fitted acceleration's standard error times ``cue_se`` is added in quadrature to
            ``turn_sigma`` and ``brake_sigma``, so a braking estimate the samples barely show
            moves the weights less than one they show clearly. None: every estimate alike.
        heading_m, heading_sigma, heading_tol: the heading cue of the route posterior. The
            way the track has driven over its last ``heading_m`` metres of travel (the chord of
            its trail) against each path's way over the same length up to the track's arc
            length on it: a difference beyond ``heading_tol`` radians multiplies the weight
            by ``exp(-((difference - heading_tol) / heading_sigma)^2 / 2)``. Where two paths
            part, the way the vehicle turns tells them apart before its offset from the one
            it leaves does (2.5 m onto a path that bears off at 0.2 rad, a car is 0.5 m off the
            other, a built path's own error, and its way over the last 5 m is 0.1 rad from
            it). Where the paths share the road it is alike for all of them and cancels. A
            track whose trail is shorter than ``heading_m`` gets no heading cue. None: off.
        weight_floor: no hypothesis weighs less than this share of its best one before
            normalising (a rare manoeuvre keeps some weight).
        evidence_s: the route posterior's memory. Not None: each hypothesis's lateral-offset
            log-likelihood ``-d^2 / (2 sigma^2)`` (``d`` capped at ``d_path``, the cap where the
            track is off the path) is summed over the track's whole life, every tick counting
            ``dt / evidence_s`` (neighbouring ticks are not independent looks). What the paths
            share cancels when normalising; where they part, every tick since counts. A path
            the track joins later starts level with its best one; the term multiplies the
            windowed one above. None (the default): the windowed term alone. Measured on the
            tuning suite (docs/risk.md), the whole-life term changed nothing with
            ``evidence_tol`` 0.5 and lost detections without it: a built path's steady
            lateral error, summed over seconds, picked between paths of one lane.
        evidence_tol: offsets up to this many metres are no evidence against a path (a built
            path's own lateral error: summed over seconds, a steady 0.3 m between two paths
            of one lane would otherwise decide between them).
        turn_prior: weight each hypothesis by how often its path is taken (the path map's
            ``turn_counts``, plus the tracks this predictor saw finish on a path), floored at
            ``weight_floor`` of the most taken path. Without counts, all paths alike.
        finish_share: a finished track counts for the path its last weights gave at least
            this share (a track that ended undecided counts for none).
        continue_paths: a hypothesis whose path ends within the horizon (what is left of it
            is shorter than the vehicle's reach, ``speed * horizon_s``, and ``min_reach_m``)
            is dropped where the same vehicle is also on a path that continues it (passes
            within 1.5 m of its end) and goes on at least ``continue_m`` further: the next
            zone's path is where it goes, not a straight line past the end of the one it
            leaves. A shorter turn of the same zone, which parts before its end, stays. (On
            our town, the vehicle crossing from one zone to the next had two of its five
            hypotheses on the ending paths: 40% of its weight on futures that could meet
            nothing at the junction ahead.)
        arrival_m, arrival_tol_m: a path a track comes onto on its way (first associated
            with it once the track has travelled ``arrival_m``) is one it came along only where,
            ``arrival_m`` of travel before, the track was within ``arrival_tol_m`` of the path's
            part behind that point. Otherwise the vehicle arrived from elsewhere and the path
            is not one of its hypotheses for the rest of the track's life, unless it would
            leave the track none: a car circulating on a roundabout passes each entry, whose
            paths share the ring from there on, and held most of its weight on the entry's
            routes (our town's roundabout, the seed 31 tuning video: two of its five
            background false alarms at 0.85, docs/risk.md). A lane change keeps its new
            lane's paths (the lane beside is within the tolerance), and so does a vehicle
            merging from a side road that has its own path. None: off.
    """

    d_path: float = 2.5
    history_l: int = 5
    history_k: int = 2
    horizon_s: float = 3.0
    n_future: int = 30
    reverse_tol: float = 1.0
    reverse_m: float | None = 2.0
    max_coast_s: float = 0.15
    weight_sigma: float | None = 0.75
    min_age: int | None = None
    accel_ticks: int = 20
    max_decel: float = 8.0
    max_accel: float = 2.0
    turn_lateral: float | None = 4.5
    turn_slack: float = 3.0
    turn_sigma: float = 1.0
    brake_slack: float | None = 1.0
    brake_sigma: float = 1.0
    cue_s: float | None = None
    cue_se: float | None = 2.0
    heading_m: float | None = 5.0
    heading_sigma: float = 0.15
    heading_tol: float = 0.05
    weight_floor: float = 0.05
    evidence_s: float | None = None
    evidence_tol: float = 0.5
    turn_prior: bool = True
    finish_share: float = 0.9
    continue_paths: bool = True
    min_reach_m: float = 10.0
    continue_m: float = 10.0
    arrival_m: float | None = 25.0
    arrival_tol_m: float = 4.0

    def __post_init__(self) -> None:
        if not self.d_path > 0:
            raise ValueError(f"d_path must be > 0, got {self.d_path!r}")
        if self.history_l < 1 or self.history_k < 1:
            raise ValueError(
                f"history_l and history_k must be >= 1, got {self.history_l!r}, {self.history_k!r}"
            )
        if not self.horizon_s > 0:
            raise ValueError(f"horizon_s must be > 0, got {self.horizon_s!r}")
        if self.n_future < 2:
            raise ValueError(f"n_future must be >= 2, got {self.n_future!r}")
        if self.reverse_tol < 0:
            raise ValueError(f"reverse_tol must be >= 0, got {self.reverse_tol!r}")
        if self.reverse_m is not None and not self.reverse_m >= 0:
            raise ValueError(f"reverse_m must be None or >= 0, got {self.reverse_m!r}")
        if self.min_age is not None and self.min_age < 1:
            raise ValueError(f"min_age must be >= 1, got {self.min_age!r}")
        if self.accel_ticks < 0 or (0 < self.accel_ticks < self.min_accel_ticks):
            raise ValueError(
                f"accel_ticks must be 0 or >= max(span, 3) = {self.min_accel_ticks}, "
                f"got {self.accel_ticks!r}"
            )
        if self.cue_s is not None and not self.cue_s > 0:
            raise ValueError(f"cue_s must be > 0 or None, got {self.cue_s!r}")
        if self.cue_se is not None and not self.cue_se >= 0:
            raise ValueError(f"cue_se must be >= 0 or None, got {self.cue_se!r}")
        if self.heading_m is not None and not 0 < self.heading_m <= TRAIL_REACH_M:
            raise ValueError(
                f"heading_m must be None or in (0, {TRAIL_REACH_M}], got {self.heading_m!r}"
            )
        if not self.heading_sigma > 0 or not self.heading_tol >= 0:
            raise ValueError(
                "heading_sigma must be > 0 and heading_tol >= 0, got "
                f"{self.heading_sigma!r}, {self.heading_tol!r}"
            )
        if self.evidence_s is not None and not self.evidence_s > 0:
            raise ValueError(f"evidence_s must be > 0 or None, got {self.evidence_s!r}")
        if not 0.0 < self.finish_share <= 1.0:
            raise ValueError(f"finish_share must be in (0, 1], got {self.finish_share!r}")
        if self.arrival_m is not None and not self.arrival_m > 0:
            raise ValueError(f"arrival_m must be > 0 or None, got {self.arrival_m!r}")
        if not self.arrival_tol_m > 0:
            raise ValueError(f"arrival_tol_m must be > 0, got {self.arrival_tol_m!r}")
        if not (self.max_decel >= 0 and self.max_accel >= 0):
            raise ValueError(
                f"max_decel and max_accel must be >= 0, got {self.max_decel!r}, {self.max_accel!r}"
            )

    @property
    def span(self) -> int:
        """History ticks the downsampled window covers."""
        return (self.history_l - 1) * self.history_k + 1

    @property
    def min_accel_ticks(self) -> int:
        """The fewest ticks an acceleration is fitted over (other than 0, none): the window,
        and at least 3."""
        return max(self.span, 3)

    def coasting(self, t: float, last_hit: ArrayLike) -> NDArray[np.bool_]:
        """Which tracks, last detected at ``last_hit`` (s), coast at ``t``: not detected within
        ``max_coast_s``, so not predicted."""
        return np.asarray(t - np.asarray(last_hit) > self.max_coast_s + TIME_SLACK_S)

    def future_times(self) -> FloatArray:
        """``(n_future,)`` seconds ahead of now."""
        return self.horizon_s * np.arange(1, self.n_future + 1) / self.n_future


@dataclass(frozen=True)
class Predictions:
    """Path hypotheses of all vehicles at one tick, struct of arrays over H hypotheses.

    Attributes:
        owner: ``(H,) int64`` track id, grouped (all hypotheses of a track are adjacent).
        path: ``(H,) int64`` index into ``path_ids``.
        index: ``(H,) int64`` nearest path point now.
        s: ``(H,) float64`` arc length along the path now, metres.
        speed: ``(H,) float64`` m/s along the path.
        future: ``(H, N, 2) float64`` predicted positions, metres.
        times: ``(N,) float64`` seconds ahead for each future point.
        path_ids: names of the paths.
        weight: ``(H,) float64`` each hypothesis's share of its vehicle, summing to 1 per
            vehicle (uniform when not given).
        accel: ``(H,) float64`` m/s^2 along the path the forecast follows; NaN where the
            history is too short to tell (the forecast then keeps the speed).
    """

    owner: IntArray
    path: IntArray
    index: IntArray
    s: FloatArray
    speed: FloatArray
    future: FloatArray
    times: FloatArray
    path_ids: tuple[str, ...]
    weight: FloatArray | None = None
    accel: FloatArray | None = None

    def __post_init__(self) -> None:
        h, n = len(self.owner), len(self.times)
        if self.accel is None:
            object.__setattr__(self, "accel", np.full(h, np.nan))
        elif np.shape(self.accel) != (h,):
            raise ValueError(f"Predictions.accel has shape {np.shape(self.accel)}, expected {(h,)}")
        for name, shape in (
            ("path", (h,)),
            ("index", (h,)),
            ("s", (h,)),
            ("speed", (h,)),
            ("future", (h, n, 2)),
        ):
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"Predictions.{name} has shape {got}, expected {shape}")
        if h:
            starts, _ = self.blocks()
            if len(np.unique(self.owner)) != len(starts):
                raise ValueError("Predictions.owner must list each track's hypotheses together")
        if self.weight is None:
            _, inv, counts = np.unique(self.owner, return_inverse=True, return_counts=True)
            object.__setattr__(self, "weight", 1.0 / counts[inv].astype(np.float64))
        elif np.shape(self.weight) != (h,):
            raise ValueError(
                f"Predictions.weight has shape {np.shape(self.weight)}, expected {(h,)}"
            )

    def __len__(self) -> int:
        return len(self.owner)

    @classmethod
    def empty(cls, times: FloatArray, path_ids: Sequence[str]) -> Predictions:
        """No hypotheses."""
        z = np.zeros(0, dtype=np.int64)
        return cls(
            z,
            z.copy(),
            z.copy(),
            np.zeros(0),
            np.zeros(0),
            np.zeros((0, len(times), 2)),
            times,
            tuple(path_ids),
        )

    def blocks(self) -> tuple[IntArray, IntArray]:
        """Each vehicle's first hypothesis row and its number of hypotheses, in row order
        (the hypotheses of a track are adjacent)."""
        h = len(self.owner)
        change = np.flatnonzero(np.diff(self.owner) != 0) + 1
        start = np.concatenate([[0], change]).astype(np.int64)
        count = np.diff(np.concatenate([start, [h]])).astype(np.int64)
        return start, count

    def by_track(self) -> dict[int, list[int]]:
        """Hypothesis rows of each track id."""
        out: dict[int, list[int]] = {}
        for row, tid in enumerate(self.owner.tolist()):
            out.setdefault(int(tid), []).append(row)
        return out


def travel(speed: FloatArray, accel: FloatArray, times: FloatArray, accel_s: float) -> FloatArray:
    """Distance covered by ``times`` ``(N,)`` at constant acceleration from ``speed``, per row
    ``(H,)``: a braking vehicle stops where its speed reaches 0 (it does not reverse), one
    speeding up does so for at most ``accel_s`` seconds, then keeps its speed. ``(H, N)``."""
    v = np.asarray(speed, dtype=np.float64)[:, None]
    a = np.asarray(accel, dtype=np.float64)[:, None]
    t = np.asarray(times, dtype=np.float64)[None, :]
    braking = a < 0
    t_stop = np.where(braking, v / np.maximum(-a, 1e-12), np.inf)
    t_acc = np.where(braking, np.minimum(t, t_stop), np.minimum(t, accel_s))
    d = v * t_acc + 0.5 * a * t_acc**2
    cruise = np.where(braking, 0.0, v + a * t_acc)  # speed after the acceleration phase
    return np.asarray(d + cruise * (t - t_acc), dtype=np.float64)


class AssociationHistory:
    """Ring buffer of per-track arc lengths along every path, one slot per tick.

    ``s[row, slot, path]`` is the arc length of the track's association with that path at that
    tick, NaN where not associated; ``index`` holds the path point index (-1 where none).
    ``evidence[row, path]`` is the route log-likelihood summed over the track's whole life
    (:meth:`add_evidence`), NaN for paths the track was never associated with;
    ``travel[row, path]`` the track's net travel along the path (m), summed over consecutive
    ticks it was associated with it. Each track's trail (:meth:`position_back`) keeps its last
    ``TRAIL_SLOTS`` positions at least ``TRAIL_STEP_M`` apart, with the distance travelled to
    each; ``joined[row, path]`` marks the associations new this tick (not there the tick
    before), and ``came_in[row, path]`` the paths a track arrived on from elsewhere
    (:attr:`PredictionConfig.arrival_m`), kept for its life.
    """

    def __init__(self, n_paths: int, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity!r}")
        self.n_paths = n_paths
        self.capacity = capacity
        self.t = np.full(capacity, np.nan)
        self.s = np.full((0, capacity, n_paths), np.nan)
        self.index = np.full((0, capacity, n_paths), -1, dtype=np.int64)
        self.dist = np.full((0, capacity, n_paths), np.nan)
        self.ids = np.zeros(0, dtype=np.int64)
        self.age = np.zeros(0, dtype=np.int64)  # ticks recorded per track
        self.evidence = np.full((0, n_paths), np.nan)
        self.cue = np.full((0, n_paths), np.nan)  # smoothed speed-profile cue (cue_s)
        self.travel = np.zeros((0, n_paths))
        self.joined = np.zeros((0, n_paths), dtype=bool)
        self.came_in = np.zeros((0, n_paths), dtype=bool)
        self.trail_xy = np.zeros((0, TRAIL_SLOTS, 2))
        self.trail_s = np.full((0, TRAIL_SLOTS), np.nan)  # travel to each trail point, m
        self.trail_head = np.zeros(0, dtype=np.int64)  # newest trail slot, -1: none yet
        self.head = -1  # slot of the newest tick
        self.ticks = 0

    def record(
        self,
        t: float,
        track_ids: ArrayLike,
        assoc: Association,
        xy: ArrayLike | None = None,
    ) -> None:
        """Store one tick: ``assoc.det`` indexes ``track_ids``; tracks not listed are dropped.
        ``xy``: the tracks' positions ``(V, 2)``, for their trails (None: trails unchanged)."""
        ids = np.asarray(track_ids, dtype=np.int64).reshape(-1)
        pos = {int(v): k for k, v in enumerate(self.ids)}
        rows = np.array([pos.get(int(v), -1) for v in ids], dtype=np.int64)
        s = np.full((len(ids), self.capacity, self.n_paths), np.nan)
        index = np.full((len(ids), self.capacity, self.n_paths), -1, dtype=np.int64)
        dist = np.full((len(ids), self.capacity, self.n_paths), np.nan)
        old = rows >= 0
        last = self.s[rows[old], self.head, :] if self.head >= 0 else None  # the last tick's
        s[old] = self.s[rows[old]]
        index[old] = self.index[rows[old]]
        dist[old] = self.dist[rows[old]]
        self.head = (self.head + 1) % self.capacity
        self.ticks += 1
        self.t[self.head] = t
        s[:, self.head, :] = np.nan
        index[:, self.head, :] = -1
        dist[:, self.head, :] = np.nan
        s[assoc.det, self.head, assoc.path] = assoc.arc
        index[assoc.det, self.head, assoc.path] = assoc.index
        dist[assoc.det, self.head, assoc.path] = assoc.dist
        # Net travel along each path: this tick's arc length less the last tick's, where the
        # track was associated with the path at both.
        travel = np.zeros((len(ids), self.n_paths))
        if last is not None:
            travel[old] = self.travel[rows[old]] + np.nan_to_num(s[old, self.head, :] - last)
        age = np.ones(len(ids), dtype=np.int64)
        age[old] += self.age[rows[old]]
        evidence = np.full((len(ids), self.n_paths), np.nan)
        evidence[old] = self.evidence[rows[old]]
        cue = np.full((len(ids), self.n_paths), np.nan)
        cue[old] = self.cue[rows[old]]
        came_in = np.zeros((len(ids), self.n_paths), dtype=bool)
        came_in[old] = self.came_in[rows[old]]
        before = np.zeros((len(ids), self.n_paths), dtype=bool)
        if last is not None:
            before[old] = ~np.isnan(last)
        self.joined = ~np.isnan(s[:, self.head, :]) & ~before
        self._move_trails(rows, old, len(ids))
        self.s, self.index, self.dist, self.ids, self.age = s, index, dist, ids, age
        self.evidence, self.cue, self.travel, self.came_in = evidence, cue, travel, came_in
        if xy is not None:
            self._extend_trails(np.asarray(xy, dtype=np.float64).reshape(-1, 2))

    def _move_trails(self, rows: IntArray, old: NDArray[np.bool_], n: int) -> None:
        """The trails in the new tick's row order (a new track's empty)."""
        xy = np.zeros((n, TRAIL_SLOTS, 2))
        s = np.full((n, TRAIL_SLOTS), np.nan)
        head = np.full(n, -1, dtype=np.int64)
        xy[old], s[old], head[old] = (
            self.trail_xy[rows[old]],
            self.trail_s[rows[old]],
            self.trail_head[rows[old]],
        )
        self.trail_xy, self.trail_s, self.trail_head = xy, s, head

    def _extend_trails(self, xy: FloatArray) -> None:
        """Each track's position joins its trail where it is ``TRAIL_STEP_M`` or more from
        the newest point (or the trail is empty); NaN rows (a coasting track's) do not."""
        r = np.arange(len(xy))
        h = self.trail_head
        fresh = h < 0
        last_xy = self.trail_xy[r, np.maximum(h, 0)]
        last_s = np.where(fresh, 0.0, self.trail_s[r, np.maximum(h, 0)])
        step = np.hypot(*(xy - last_xy).T)
        seen = np.isfinite(xy).all(axis=1)
        grow = seen & (fresh | (step >= TRAIL_STEP_M))
        k = np.flatnonzero(grow)
        slot = (np.maximum(h[k], -1) + 1) % TRAIL_SLOTS
        self.trail_xy[k, slot] = xy[k]
        self.trail_s[k, slot] = np.where(fresh[k], 0.0, last_s[k] + step[k])
        self.trail_head[k] = slot

    def position_back(self, rows: IntArray, distance: float) -> FloatArray:
        """``(n, 2)``: where each track of ``rows`` was ``distance`` metres of travel ago (the
        newest trail point at least that far back); NaN where its trail does not reach."""
        rows = np.asarray(rows, dtype=np.int64)
        if not len(rows):
            return np.zeros((0, 2))
        s = self.trail_s[rows]
        newest = s[np.arange(len(rows)), np.maximum(self.trail_head[rows], 0)]
        far = np.where(np.isnan(s), np.inf, s) <= (newest - distance)[:, None]
        k = np.argmax(np.where(far, s, -np.inf), axis=1)
        out = self.trail_xy[rows, k].copy()
        out[~far.any(axis=1)] = np.nan
        return np.asarray(out, dtype=np.float64)

    def smooth_cue(
        self, rows: IntArray, paths: IntArray, cue: FloatArray, alpha: float
    ) -> FloatArray:
        """Each hypothesis's cue moved ``alpha`` of the way from its smoothed value to ``cue``
        (a hypothesis without one starts at ``cue``); stored, and returned."""
        old = self.cue[rows, paths]
        out = np.where(np.isnan(old), cue, old + alpha * (cue - old))
        self.cue[rows, paths] = out
        return np.asarray(out)

    def add_evidence(self, loglik: FloatArray, cap: float, weight: float) -> None:
        """Add one tick's route log-likelihood ``(V, P)`` (NaN: not associated now) times
        ``weight``. Paths already in a track's evidence and not associated now get ``cap``; a
        path associated for the first time starts at the track's best evidence so far."""
        ev = self.evidence
        fresh = np.isnan(ev) & ~np.isnan(loglik)
        if fresh.any():
            best = np.nanmax(np.where(np.isnan(ev), -np.inf, ev), axis=1, initial=-np.inf)
            start = np.where(np.isfinite(best), best, 0.0)
            ev[fresh] = np.broadcast_to(start[:, None], ev.shape)[fresh]
        live = ~np.isnan(ev)
        ev[live] += weight * np.where(np.isnan(loglik), cap, loglik)[live]

    def retained_slots(self, l_samples: int, k_stride: int) -> IntArray:
        """Slots of the downsampled history, newest first (fewer while the buffer fills)."""
        n = min(l_samples, (min(self.ticks, self.capacity) - 1) // k_stride + 1)
        return np.asarray((self.head - k_stride * np.arange(n)) % self.capacity, dtype=np.int64)


class Predictor:
    """Association (Alg. 2) + history + prediction (Alg. 4) for all tracks of a site."""

    def __init__(self, path_map: PathMap, config: PredictionConfig | None = None) -> None:
        self.path_map = path_map
        self.config = config or PredictionConfig()
        self.history = AssociationHistory(
            len(path_map), max(self.config.span, self.config.accel_ticks)
        )
        self._times = self.config.future_times()
        self._curves: tuple[FloatArray, IntArray, IntArray] | None = None
        counts = path_map.rules.turn_counts if path_map.rules is not None else {}
        self.built: FloatArray = np.array([float(counts.get(p, 0.0)) for p in path_map.ids])
        self.seen: FloatArray = np.zeros(len(path_map))  # tracks seen finishing on each path
        self._last_t: float | None = None  # the previous tick's time
        self._lengths = np.array([p.length for p in path_map.paths], dtype=np.float64)
        # _continues[x, y]: path y passes by the end of path x (the road on, e.g. the next
        # zone's path), unlike a turn of x's own zone that parted from it before its end.
        self._continues = np.zeros((len(path_map), len(path_map)), dtype=bool)
        if len(path_map):
            ends = np.array([p.points[-1] for p in path_map.paths])
            near = path_map.associate(ends, CONTINUES_M)
            self._continues[near.det, near.path] = True
            np.fill_diagonal(self._continues, False)
        self._decided: dict[int, int] = {}  # track id -> path its weights settled on

    def _handed_on(
        self,
        rows: IntArray,
        paths: IntArray,
        s_now: FloatArray,
        speed: FloatArray,
        ok: NDArray[np.bool_],
    ) -> NDArray[np.bool_]:
        """Hypotheses whose path ends within the vehicle's reach where the same vehicle is on
        a path that continues it (passes within ``CONTINUES_M`` of its end) and goes on
        ``continue_m`` further (``continue_paths``). ``rows`` sorted, as ``np.nonzero`` gives
        them."""
        cfg = self.config
        left = self._lengths[paths] - s_now
        reach = np.maximum(speed * cfg.horizon_s, cfg.min_reach_m)
        ending = np.flatnonzero((left < reach) & ok)
        drop = np.zeros(len(rows), dtype=bool)
        # Every ending hypothesis against every hypothesis of its vehicle, in one operation.
        lo = np.searchsorted(rows, rows[ending], "left")
        n = np.searchsorted(rows, rows[ending], "right") - lo
        e = np.repeat(ending, n)
        g = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n - lo, n)
        on = ok[g] & self._continues[paths[e], paths[g]] & (left[g] > left[e] + cfg.continue_m)
        drop[e[on]] = True
        return drop

    @property
    def turn_counts(self) -> FloatArray:
        """The route prior's counts per path: path building's (the map's ``turn_counts``) plus
        the tracks seen finishing on each."""
        return self.built + self.seen

    def seen_counts(self) -> dict[str, float]:
        """Tracks seen finishing on each path (by this predictor, and those handed to
        :meth:`add_seen`): what a restarted service keeps, apart from path building's."""
        return {p: float(n) for p, n in zip(self.path_map.ids, self.seen, strict=True) if n}

    def add_seen(self, counts: Mapping[str, float]) -> list[str]:
        """Counts seen before (a previous run's :meth:`seen_counts`) join the prior; returns
        the path ids the map does not have (not counted)."""
        unknown = []
        for p, n in counts.items():
            k = self.path_map.index_of.get(p)
            if k is None:
                unknown.append(p)
                continue
            self.seen[k] += n
        return unknown

    def _count_finished(
        self, ids: IntArray, owner: IntArray, path: IntArray, w: FloatArray
    ) -> None:
        """Tracks gone since the last tick count for the path their last weights gave at
        least ``finish_share``; the live ones' current choice is remembered."""
        live = set(ids.tolist())
        for v in [v for v in self._decided if v not in live]:
            self.seen[self._decided.pop(v)] += 1.0
        settled = w >= self.config.finish_share
        undecided = set(owner[~settled].tolist()) - set(owner[settled].tolist())
        for v in undecided:
            self._decided.pop(v, None)
        for v, p in zip(owner[settled].tolist(), path[settled].tolist(), strict=True):
            self._decided[v] = p

    def _arrivals(self) -> None:
        """Mark the paths a track arrived on from elsewhere (``arrival_m``): among this tick's
        new associations, those where the track's position ``arrival_m`` of travel ago lies
        further than ``arrival_tol_m`` from the path's part behind its arc length now."""
        cfg, hist = self.config, self.history
        if cfg.arrival_m is None:
            return
        rows, paths = np.nonzero(hist.joined & ~hist.came_in)
        if not len(rows):
            return
        back = hist.position_back(rows, cfg.arrival_m)
        arc = hist.s[rows, hist.head, paths]
        for r, p, xy, s_now in zip(rows, paths, back, arc, strict=True):
            if np.isnan(xy[0]):
                continue  # not travelled that far: it may have come either way
            path = self.path_map.paths[p]
            behind = path.points[path.arc < s_now - cfg.arrival_tol_m]
            if len(behind) and np.min(np.hypot(*(behind - xy).T)) > cfg.arrival_tol_m:
                hist.came_in[r, p] = True

    def _route_evidence(self, dt: float, assoc: Association) -> None:
        """Whole-life route evidence (``evidence_s``); ``dt`` the time since the last tick."""
        cfg, hist = self.config, self.history
        if cfg.evidence_s is None or cfg.weight_sigma is None:
            return
        two_s2 = 2 * cfg.weight_sigma**2
        loglik = np.full(hist.evidence.shape, np.nan)
        off = np.maximum(np.minimum(assoc.dist, cfg.d_path) - cfg.evidence_tol, 0.0)
        loglik[assoc.det, assoc.path] = -(off**2) / two_s2
        # The first tick of the first track has no dt: it counts as one typical tick would not;
        # it only starts the evidence (level for all paths of a track).
        cap = -(max(cfg.d_path - cfg.evidence_tol, 0.0) ** 2) / two_s2
        hist.add_evidence(loglik, cap, min(dt, 1.0) / cfg.evidence_s)

    def _heading_cue(
        self, rows: IntArray, paths: IntArray, s_now: FloatArray, pos: FloatArray
    ) -> FloatArray:
        """Log factor per hypothesis of the heading cue (``heading_m``): the chord of the
        track's trail from ``heading_m`` of travel back to ``pos`` now, against the chord of
        the same length along the path up to ``s_now``; 0 where the trail is shorter."""
        cfg = self.config
        assert cfg.heading_m is not None
        back = self.history.position_back(rows, cfg.heading_m)
        out = np.zeros(len(rows))
        ok = ~np.isnan(back[:, 0])
        if not ok.any():
            return out
        way = pos[rows[ok]] - back[ok]
        s = s_now[ok]
        ends = self.path_map.positions(paths[ok], np.stack([s - np.hypot(*way.T), s], axis=1))
        along = ends[:, 1] - ends[:, 0]
        turn = np.arctan2(way[:, 1], way[:, 0]) - np.arctan2(along[:, 1], along[:, 0])
        off = np.abs((turn + np.pi) % (2 * np.pi) - np.pi)
        out[ok] = -0.5 * (np.maximum(off - cfg.heading_tol, 0.0) / cfg.heading_sigma) ** 2
        return out

    def _prior(self, paths: IntArray) -> FloatArray:
        """Log turn-ratio prior per hypothesis (0 where the site has no counts)."""
        cfg, counts = self.config, self.turn_counts
        if not cfg.turn_prior or not counts.any():
            return np.zeros(len(paths))
        c = np.maximum(counts, cfg.weight_floor * counts.max())
        return np.asarray(np.log(c[paths] / counts.max()))

    def _acceleration(
        self, t: float, rows: IntArray, paths: IntArray
    ) -> tuple[FloatArray, FloatArray]:
        """Least-squares acceleration (m/s^2) of arc length over the last ``accel_ticks`` ticks,
        per hypothesis, clipped; 0 where it is within twice its standard error of 0; NaN
        (unknown) where fewer than half the ticks, or under 0.3 s, were associated with that
        path. And its standard error (0 where unknown)."""
        cfg, hist = self.config, self.history
        n = min(cfg.accel_ticks, hist.ticks, hist.capacity)
        slots = (hist.head - np.arange(n)) % hist.capacity
        s = hist.s[rows[:, None], slots[None, :], paths[:, None]]  # (H, n)
        tt = np.broadcast_to(hist.t[slots] - t, s.shape)
        w = ~np.isnan(s)
        cnt = w.sum(axis=1)
        span = np.where(w, tt, np.inf).min(axis=1)
        # Times centred per hypothesis: a well-conditioned 3x3 normal system each.
        tm = np.where(w, tt, 0).sum(axis=1) / np.maximum(cnt, 1)
        x = np.where(w, tt - tm[:, None], 0.0)
        y = np.where(w, s, 0.0)
        ym = y.sum(axis=1) / np.maximum(cnt, 1)
        y = np.where(w, y - ym[:, None], 0.0)
        q = np.where(w, x * x, 0.0)
        m = np.empty((len(rows), 3, 3))
        cols = (w.astype(np.float64), x, q)
        for i in range(3):
            for j in range(3):
                m[:, i, j] = (cols[i] * cols[j]).sum(axis=1)
        rhs = np.stack([(c * y).sum(axis=1) for c in cols], axis=1)
        ok = (cnt >= max(3, n // 2)) & (-span >= 0.3 - TIME_SLACK_S)
        accel, se = np.full(len(rows), np.nan), np.zeros(len(rows))
        sel = np.flatnonzero(ok)
        sel = sel[np.abs(np.linalg.det(m[sel])) > 1e-12]
        if len(sel):
            inv = np.linalg.inv(m[sel])
            sol = np.einsum("hij,hj->hi", inv, rhs[sel])
            fit = sol[:, 0:1] * cols[0][sel] + sol[:, 1:2] * x[sel] + sol[:, 2:3] * q[sel]
            rss = (np.where(w[sel], y[sel] - fit, 0.0) ** 2).sum(axis=1)
            sigma_a = 2.0 * np.sqrt(rss / np.maximum(cnt[sel] - 3, 1) * inv[:, 2, 2])
            a = 2.0 * sol[:, 2]
            # Only an acceleration the samples show (beyond twice its standard error) bends
            # the forecast: position noise would otherwise curve every steady vehicle's path.
            accel[sel] = np.where(np.abs(a) > 2.0 * sigma_a, a, 0.0)
            se[sel] = sigma_a
        return np.asarray(np.clip(accel, -cfg.max_decel, cfg.max_accel)), se  # NaN stays NaN

    def _curve_speeds(self, p: int) -> FloatArray:
        """Curve speed (m/s) of path ``p`` every metre of arc length (:meth:`_curve_table`
        keeps them)."""
        path = self.path_map.paths[p]
        s1 = np.arange(0.0, path.length + 1.0, 1.0)
        tan = path.tangent(s1)
        theta = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
        # Heading smoothed over a few metres: a built path's noise is not a curve.
        theta = gaussian_filter1d(theta, CURVE_SMOOTH_M, mode="nearest")
        kappa = np.abs(np.gradient(theta, s1)) if len(s1) > 1 else np.zeros(len(s1))
        lat = self.config.turn_lateral or 1.0
        v = np.sqrt(lat / np.maximum(kappa, 1e-4))
        # A path's first and last metres curl where few traversals were seen: no curve there.
        edge = (s1 < CURVE_EDGE_M) | (s1 > path.length - CURVE_EDGE_M)
        v[edge] = np.inf
        return v

    def _curve_need(self, paths: IntArray, s_now: FloatArray, speed: FloatArray) -> FloatArray:
        """Per hypothesis, the deceleration (m/s^2, at least 0) its path's curves ahead within
        the horizon ask of the vehicle at its speed to take them at their curve speed."""
        cfg = self.config
        if not len(paths):
            return np.zeros(0)
        table, first, size = self._curve_table()
        ahead = np.arange(1.0, 1.0 + max(float(speed.max(initial=0.0)) * cfg.horizon_s, 10.0))
        last = (size[paths] - 1)[:, None]
        j = np.clip(np.floor(s_now)[:, None] + ahead[None, :], 0, last)
        dist = np.maximum(j - s_now[:, None], 1.0)
        v = speed[:, None]
        within = dist <= np.maximum(v * cfg.horizon_s, 10.0)
        vc = table[first[paths][:, None] + j.astype(np.int64)]
        need = np.where(within, (v**2 - vc**2) / (2.0 * dist), 0.0)
        return np.asarray(np.maximum(need.max(axis=1), 0.0), dtype=np.float64)

    def _curve_table(self) -> tuple[FloatArray, IntArray, IntArray]:
        """Every path's curve speeds on one axis: the speeds, each path's first entry and
        count (built once)."""
        if self._curves is None:
            speeds = [self._curve_speeds(p) for p in range(len(self.path_map))]
            size = np.array([len(v) for v in speeds], dtype=np.int64)
            first = np.cumsum(size) - size
            table = np.concatenate(speeds) if speeds else np.zeros(0)
            self._curves = (table, first, size)
        return self._curves

    def predict(
        self,
        t: float,
        track_ids: ArrayLike,
        xy: ArrayLike,
        velocity: ArrayLike | None = None,
        coasting: ArrayLike | None = None,
    ) -> Predictions:
        """Associate the tracks' current positions, record them, and predict their futures.

        Args:
            t: tick time, seconds.
            track_ids: ``(V,)`` ids of the live tracks.
            xy: ``(V, 2)`` their positions, metres.
            velocity: ``(V, 2)`` m/s, used where the history is too short for a slope.
            coasting: ``(V,) bool``, tracks not detected lately (``max_coast_s``): they keep
                their history, this tick a gap in it, and are not predicted. A track left out
                of ``track_ids`` loses its history: one missed frame too many would restart a
                vehicle seen every other frame (measured at 10 fps) from nothing. None: none.

        Returns:
            :class:`Predictions` for every track that has at least one hypothesis.
        """
        cfg = self.config
        ids = np.asarray(track_ids, dtype=np.int64).reshape(-1)
        pos = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        vel = (
            np.zeros_like(pos)
            if velocity is None
            else np.asarray(velocity, dtype=np.float64).reshape(-1, 2)
        )
        gap = (
            np.zeros(len(ids), dtype=bool)
            if coasting is None
            else np.asarray(coasting, dtype=bool).reshape(-1)
        )
        assoc = self.path_map.associate(pos, cfg.d_path)
        if gap.any():
            keep = ~gap[assoc.det]
            a = assoc
            assoc = Association(a.det[keep], a.path[keep], a.index[keep], a.dist[keep], a.arc[keep])
        hist = self.history
        hist.record(t, ids, assoc, np.where(gap[:, None], np.nan, pos))
        dt = 0.0 if self._last_t is None else max(t - self._last_t, 0.0)
        self._last_t = t
        self._route_evidence(dt, assoc)
        self._arrivals()
        if not len(ids) or not len(self.path_map):
            self._count_finished(ids, ids[:0], ids[:0], np.zeros(0))
            return Predictions.empty(self._times, self.path_map.ids)

        slots = hist.retained_slots(cfg.history_l, cfg.history_k)
        s_ret = hist.s[:, slots, :]  # (V, L, P)
        seen = ~np.isnan(s_ret)
        newest = seen[:, 0, :]
        # A track younger than the window has NaN rows at the start: only its own samples count.
        alive = np.any(seen, axis=2)  # (V, L) samples where the track had any association
        alive[:, 0] = True
        consistent = np.all(seen | ~alive[:, :, None], axis=1) & newest
        empty = ~consistent.any(axis=1)
        mask = np.where(empty[:, None], newest, consistent)  # (V, P)
        min_age = cfg.span if cfg.min_age is None else cfg.min_age
        mask &= ((hist.age >= min_age) & ~gap)[:, None]

        # Least-squares slope of arc length over time, per (track, path).
        tt = (hist.t[slots] - t)[None, :, None]
        w = seen.astype(np.float64)
        sw = w.sum(axis=1)
        s0 = np.where(seen, s_ret, 0.0)
        tm = (w * tt).sum(axis=1) / np.maximum(sw, 1)
        sm = (w * s0).sum(axis=1) / np.maximum(sw, 1)
        dt_ = np.where(seen, tt - tm[:, None, :], 0.0)
        num = (dt_ * (s0 - sm[:, None, :])).sum(axis=1)
        den = (dt_**2).sum(axis=1)
        slope = np.where(den > 1e-9, num / np.where(den > 1e-9, den, 1.0), np.nan)

        rows, paths = np.nonzero(mask)
        s_now = s_ret[rows, 0, paths]
        speed = slope[rows, paths]
        short = np.isnan(speed)
        if short.any():
            # Too little history: project the tracker's velocity on the path direction.
            for p in np.unique(paths[short]):
                sel = short & (paths == p)
                tan = self.path_map.paths[p].tangent(s_now[sel])
                speed[sel] = np.einsum("ij,ij->i", vel[rows[sel]], tan)
        ok = speed >= -cfg.reverse_tol
        if cfg.reverse_m is not None:
            ok &= hist.travel[rows, paths] >= -cfg.reverse_m
        if cfg.continue_paths and len(rows):
            ok &= ~self._handed_on(rows, paths, s_now, np.maximum(speed, 0.0), ok)
        if len(rows):
            came = hist.came_in[rows, paths]
            if came.any():
                # A track keeps those only where it would have no hypothesis without them.
                others = np.bincount(rows[ok & ~came], minlength=len(ids)) > 0
                ok &= ~(came & others[rows])
        rows, paths, s_now, speed = rows[ok], paths[ok], s_now[ok], np.maximum(speed[ok], 0.0)

        accel, accel_se = np.full(len(rows), np.nan), np.zeros(len(rows))
        if cfg.accel_ticks and len(rows):
            accel, accel_se = self._acceleration(t, rows, paths)
            fitted = np.nan_to_num(accel)  # unknown: forecast at constant speed
            # The linear slope is the speed at the window's mean time; move it to now.
            speed = np.maximum(speed - fitted * tm[rows, paths], 0.0)
            s_fut = s_now[:, None] + travel(speed, fitted, self._times, cfg.horizon_s / 2)
        else:
            s_fut = s_now[:, None] + speed[:, None] * self._times[None, :]

        weight = np.ones(len(rows))
        if cfg.weight_sigma is not None and len(rows):
            d_ret = hist.dist[:, slots, :][rows, :, paths]  # (H, L)
            msd = np.nanmean(d_ret**2, axis=1)
            logw = -np.nan_to_num(msd, nan=cfg.d_path**2) / (2 * cfg.weight_sigma**2)
            if cfg.evidence_s is not None:
                life = np.nan_to_num(hist.evidence[rows, paths], nan=-np.inf)
                best = np.full(len(ids), -np.inf)
                np.maximum.at(best, rows, life)
                logw = logw + life - best[rows]
            weight = np.maximum(np.exp(logw), 1e-12)
        if cfg.turn_lateral is not None and len(rows):
            need = self._curve_need(paths, s_now, speed)
            braking = np.maximum(-np.nan_to_num(accel), 0.0)
            # A path whose curves ask for more braking than the vehicle shows is unlikely...
            se = 0.0 if cfg.cue_se is None else cfg.cue_se * accel_se
            z = np.maximum(need - braking - cfg.turn_slack, 0.0) / np.hypot(cfg.turn_sigma, se)
            if cfg.brake_slack is not None:
                # ... and so, the other way round, is one that leaves its braking unexplained.
                unexplained = np.maximum(braking - need - cfg.brake_slack, 0.0)
                z = np.hypot(z, unexplained / np.hypot(cfg.brake_sigma, se))
            cue = -0.5 * z**2
            if cfg.cue_s is not None:
                cue = self.history.smooth_cue(rows, paths, cue, min(dt, cfg.cue_s) / cfg.cue_s)
            weight = np.maximum(weight * np.exp(cue), 1e-12)
        if cfg.heading_m is not None and len(rows):
            weight = np.maximum(weight * np.exp(self._heading_cue(rows, paths, s_now, pos)), 1e-12)
        # What the track showed, without the prior, decides what a finished track counts for
        # (with it, the counts would feed themselves).
        shown = weight / np.bincount(rows, weights=weight, minlength=len(ids))[rows]
        self._count_finished(ids, ids[rows], paths, shown)
        weight = weight * np.exp(self._prior(paths))
        if len(rows):
            best = np.zeros(len(ids))
            np.maximum.at(best, rows, weight)
            weight = np.maximum(weight, cfg.weight_floor * best[rows])
        total = np.bincount(rows, weights=weight, minlength=len(ids))
        weight = weight / total[rows]

        future = self.path_map.positions(paths, s_fut)
        index = hist.index[rows, hist.head, paths]
        return Predictions(
            owner=ids[rows],
            path=paths.astype(np.int64),
            index=index,
            s=s_now,
            speed=speed,
            future=future,
            times=self._times,
            path_ids=tuple(self.path_map.ids),
            weight=weight,
            accel=accel,
        )
