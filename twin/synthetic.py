"""An analytic twin: a four-way crossroads with exact route geometry and scripted vehicles.

It needs no SUMO and renders nothing: it gives ground-plane centroids with known truth, fast
enough for unit tests and benchmarks, and a worked scene for ``vtwin demo`` until the SUMO twin
is in place. Right-hand traffic; arms named by compass direction (E, N, W, S).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vtwin.common.geometry import resample_polyline
from vtwin.common.paths import RoutePath

__all__ = [
    "ARMS",
    "Frame",
    "ScriptedVehicle",
    "closest_approach",
    "crossroads",
    "simulate",
    "traversals",
]

FloatArray = NDArray[np.float64]
ARMS = {"E": 0.0, "N": 90.0, "W": 180.0, "S": 270.0}
_TURN = {"straight": 180.0, "left": -90.0, "right": 90.0}


def _unit(deg: float) -> FloatArray:
    r = np.radians(deg)
    return np.array([np.cos(r), np.sin(r)])


def _bezier(p0: FloatArray, p1: FloatArray, p2: FloatArray, p3: FloatArray, n: int) -> FloatArray:
    u = np.linspace(0.0, 1.0, n)[:, None]
    return np.asarray(
        (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3,
        dtype=np.float64,
    )


def crossroads(
    center: tuple[float, float] = (0.0, 0.0),
    arm: float = 60.0,
    lane: float = 1.75,
    box: float = 8.0,
    spacing: float = 0.25,
    prefix: str = "",
) -> list[RoutePath]:
    """The 12 routes (4 approaches x straight/left/right) of a crossroads, true centrelines.

    Args:
        center: junction centre, metres.
        arm: length of each arm from the centre, metres.
        lane: lateral offset of a lane's centre from the road axis, metres.
        box: distance from the centre at which turns start and end, metres.
        spacing: resampling step, metres.
        prefix: prepended to route ids (to place several junctions in one map).

    Returns:
        Routes named ``{prefix}{from}_{turn}``, e.g. ``S_left``.
    """
    c = np.asarray(center, dtype=np.float64)
    routes = []
    for name, ang in ARMS.items():
        head_in = _unit(ang + 180.0)
        right_in = np.array([head_in[1], -head_in[0]])
        start = c + arm * _unit(ang) + lane * right_in
        entry = c + box * _unit(ang) + lane * right_in
        for turn, delta in _TURN.items():
            out_ang = (ang + delta) % 360.0
            head_out = _unit(out_ang)
            right_out = np.array([head_out[1], -head_out[0]])
            exit_ = c + box * _unit(out_ang) + lane * right_out
            end = c + arm * _unit(out_ang) + lane * right_out
            k = 0.55 * float(np.hypot(*(exit_ - entry)))
            curve = _bezier(entry, entry + k * head_in, exit_ - k * head_out, exit_, 40)
            pts = np.vstack([start, curve, end])
            routes.append(RoutePath(f"{prefix}{name}_{turn}", resample_polyline(pts, spacing)))
    return routes


def traversals(
    route: RoutePath,
    n: int,
    rng: np.random.Generator,
    noise_m: float = 0.15,
    offset_m: float = 0.3,
) -> list[FloatArray]:
    """``n`` observed drives of one route: varying speed, sampling rate, lateral offset, coverage.

    Returns:
        Time-ordered ``(M_i, 2)`` centroid sequences, metres.
    """
    out = []
    for _ in range(n):
        speed = rng.uniform(5.0, 14.0)
        fps = rng.choice([10.0, 15.0, 20.0, 30.0])
        s0 = rng.uniform(0.0, 0.1 * route.length)
        s1 = route.length - rng.uniform(0.0, 0.1 * route.length)
        s = np.arange(s0, s1, speed / fps)
        pts = route.at(s)
        tan = route.tangent(s)
        normal = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
        pts = pts + rng.uniform(-offset_m, offset_m) * normal
        pts = pts + rng.normal(0.0, noise_m, pts.shape)
        out.append(pts)
    return out


def closest_approach(a: RoutePath, b: RoutePath) -> tuple[float, float, float]:
    """Arc lengths ``(s_a, s_b)`` where two routes come closest, and that distance (metres)."""
    d = np.hypot(*(a.points[:, None, :] - b.points[None, :, :]).transpose(2, 0, 1))
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    return float(a.arc[i]), float(b.arc[j]), float(d[i, j])


@dataclass(frozen=True)
class ScriptedVehicle:
    """A vehicle entering ``route`` at time ``t0`` and driving it at constant ``speed`` (m/s)."""

    vid: int
    route: str
    t0: float
    speed: float
    s0: float = 0.0


@dataclass(frozen=True)
class Frame:
    """One frame of the analytic twin: detections with their true vehicle ids."""

    t: float
    centroids: FloatArray
    truth: NDArray[np.int64]
    truth_xy: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))


def simulate(
    routes: Sequence[RoutePath],
    vehicles: Sequence[ScriptedVehicle],
    duration: float,
    fps: float,
    rng: np.random.Generator,
    noise_m: float = 0.1,
    miss_rate: float = 0.0,
    false_rate: float = 0.0,
) -> list[Frame]:
    """Frames of scripted vehicles with centroid noise, missed and false detections.

    Args:
        routes: the route geometry vehicles follow.
        vehicles: the script.
        duration: seconds; frames at ``k / fps``.
        fps: frames per second.
        rng: random source (the only one; same seed, same frames).
        noise_m: Gaussian centroid noise, metres.
        miss_rate: probability a visible vehicle is not detected in a frame.
        false_rate: expected false detections per frame (uniform over the routes' area).
    """
    by_id = {r.id: r for r in routes}
    lo = np.min([r.points.min(axis=0) for r in routes], axis=0)
    hi = np.max([r.points.max(axis=0) for r in routes], axis=0)
    frames = []
    for k in range(int(round(duration * fps))):
        t = k / fps
        xy, ids = [], []
        for v in vehicles:
            r = by_id[v.route]
            s = v.s0 + v.speed * (t - v.t0)
            if t < v.t0 or s > r.length:
                continue
            xy.append(r.at(s))
            ids.append(v.vid)
        truth_xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        truth = np.asarray(ids, dtype=np.int64)
        seen = rng.random(len(truth)) >= miss_rate
        det = truth_xy[seen] + rng.normal(0.0, noise_m, (int(seen.sum()), 2))
        det_ids = truth[seen]
        n_false = rng.poisson(false_rate) if false_rate > 0 else 0
        if n_false:
            det = np.vstack([det, rng.uniform(lo, hi, (n_false, 2))])
            det_ids = np.concatenate([det_ids, np.full(n_false, -1, dtype=np.int64)])
        frames.append(Frame(t=t, centroids=det, truth=det_ids, truth_xy=truth_xy))
    return frames
