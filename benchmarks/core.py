"""``vtwin bench core``: K-D tree vs linear search, and the per-tick cost against the reference.

Everything is measured in one run on one machine and reported as medians; ratios compare
numbers taken side by side. A *tick* is association + prediction + collision for V vehicles on
20 paths (tracking excluded on both sides: the reference tracker solves a different problem).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vtwin.benchmarks import add_json_argument, print_result
from vtwin.common.collision import CollisionConfig, assess_collisions
from vtwin.common.paths import PathMap, RoutePath
from vtwin.common.prediction import PredictionConfig, Predictor
from vtwin.common.reference import (
    associate_linear,
    associate_reference,
    build_reference_trees,
    collision_reference,
    predict_reference,
)
from vtwin.twin.synthetic import crossroads

FloatArray = NDArray[np.float64]


def _median_s(fn: Callable[[], object], repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _wiggly_paths(n_paths: int, n_points: int, rng: np.random.Generator) -> list[RoutePath]:
    out = []
    for k in range(n_paths):
        s = np.arange(n_points) * 0.25
        phase = rng.uniform(0, 2 * np.pi)
        x = s + rng.uniform(-50, 50)
        y = 20 * np.sin(s / 40 + phase) + k * 6.0
        out.append(RoutePath(f"p{k}", np.stack([x, y], axis=1)))
    return out


def kdtree_vs_linear(repeat: int = 5, seed: int = 0) -> dict[str, float]:
    """10 paths x 2000 points, 100 queries: linear search time / K-D tree time, two ways."""
    rng = np.random.default_rng(seed)
    paths = _wiggly_paths(10, 2000, rng)
    trees = build_reference_trees({p.id: p.points for p in paths})
    pmap = PathMap(paths)
    lo, hi = pmap.bounds
    queries = rng.uniform(lo, hi, (100, 2))
    d_path = 3.0

    def linear() -> None:
        for q in queries:
            associate_linear(trees, q, d_path)

    def kdtree() -> None:
        for q in queries:
            associate_reference(trees, q, d_path)

    def linear_batch() -> None:
        for p in paths:
            d = np.hypot(*(queries[:, None, :] - p.points[None, :, :]).transpose(2, 0, 1))
            i = d.argmin(axis=1)
            _ = d[np.arange(len(queries)), i] <= d_path

    def kdtree_batch() -> None:
        pmap.associate(queries, d_path)

    t_lin, t_kd = _median_s(linear, repeat), _median_s(kdtree, repeat)
    t_lin_b, t_kd_b = _median_s(linear_batch, repeat), _median_s(kdtree_batch, repeat)
    # Batched: both sides vectorised over all queries, as the pipeline runs it. Per query: one
    # Python call per centroid and path, as the pseudocode reads; at 2000 points per path the
    # call overhead, not the search, dominates both sides there.
    return {
        "kdtree_speedup": t_lin_b / t_kd_b,
        "kdtree_speedup_per_query": t_lin / t_kd,
        "linear_batched_ms": t_lin_b * 1e3,
        "kdtree_batched_ms": t_kd_b * 1e3,
        "linear_per_query_ms": t_lin * 1e3,
        "kdtree_per_query_ms": t_kd * 1e3,
    }


class _Scene:
    """V vehicles on 20 routes through 5 crossroads, advanced one 20 fps frame per call.

    Each junction carries four routes on four distinct approach lanes (two crossing straights,
    a left turn across one of them, a right turn), and vehicles on a route start evenly spaced
    (about 12 m apart at 200 vehicles) at similar speeds: dense traffic, but traffic that could
    exist, so the share of vehicle pairs at risk is plausible.
    """

    ROUTES = ("S_straight", "W_straight", "N_left", "E_right")

    def __init__(self, n_vehicles: int, seed: int) -> None:
        routes = []
        for j in range(5):
            junction = {r.id: r for r in crossroads((150.0 * j, 0.0), prefix=f"J{j}")}
            routes += [junction[f"J{j}{name}"] for name in self.ROUTES]
        self.routes = routes
        self.rng = np.random.default_rng(seed)
        self.route_of = np.arange(n_vehicles) % len(routes)
        per_route = np.bincount(self.route_of, minlength=len(routes))
        rank = np.array([np.sum(self.route_of[:k] == r) for k, r in enumerate(self.route_of)])
        lengths = np.array([routes[r].length for r in self.route_of])
        gap = lengths / np.maximum(per_route[self.route_of], 1)
        self.s = (rank + self.rng.uniform(0.0, 0.3, n_vehicles)) * gap
        route_speed = self.rng.uniform(7.0, 13.0, len(routes))
        self.speed = route_speed[self.route_of] + self.rng.uniform(-1.0, 1.0, n_vehicles)
        self.lengths = lengths
        self.ids = np.arange(1, n_vehicles + 1)
        self.fps = 20.0
        self.t = 0.0

    def advance(self) -> tuple[float, FloatArray]:
        self.t += 1 / self.fps
        self.s = (self.s + self.speed / self.fps) % self.lengths
        xy = np.array([self.routes[r].at(s) for r, s in zip(self.route_of, self.s, strict=True)])
        return self.t, xy + self.rng.normal(0, 0.05, xy.shape)


def tick_ms(n_vehicles: int, ticks: int = 20, seed: int = 0) -> float:
    """Median ms of our association + prediction + collision at ``n_vehicles``."""
    scene = _Scene(n_vehicles, seed)
    pcfg, ccfg = PredictionConfig(), CollisionConfig()
    pred = Predictor(PathMap(scene.routes), pcfg)
    frames = [scene.advance() for _ in range(pcfg.span + ticks)]
    for t, xy in frames[: pcfg.span]:
        pred.predict(t, scene.ids, xy)
    times = []
    for t, xy in frames[pcfg.span :]:
        t0 = time.perf_counter()
        p = pred.predict(t, scene.ids, xy)
        assess_collisions(p, ccfg)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def reference_tick_ms(n_vehicles: int, ticks: int = 5, seed: int = 0) -> float:
    """Median ms of the paper's Algorithms 2, 4 and 5 as written, on the same scene."""
    scene = _Scene(n_vehicles, seed)
    pcfg, ccfg = PredictionConfig(), CollisionConfig()
    path_pts = {r.id: r.points for r in scene.routes}
    trees = build_reference_trees(path_pts)
    history: dict[int, list[dict[str, int]]] = {int(v): [] for v in scene.ids}
    frames = [scene.advance() for _ in range(pcfg.span + ticks)]

    def tick(xy: FloatArray) -> None:
        futures = {}
        for v, c in zip(scene.ids, xy, strict=True):
            h = history[int(v)]
            h.append(dict(associate_reference(trees, c, pcfg.d_path)))
            del h[: -pcfg.span]
            futures[int(v)] = predict_reference(
                h, path_pts, pcfg.history_l, pcfg.history_k, pcfg.n_future
            )
        collision_reference(futures, ccfg.d, ccfg.dt, pcfg.horizon_s)

    for _, xy in frames[: pcfg.span]:
        tick(xy)
    times = []
    for _, xy in frames[pcfg.span :]:
        t0 = time.perf_counter()
        tick(xy)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def measure(quick: bool = False) -> dict[str, Any]:
    """All core figures as one JSON-ready dict."""
    kd = kdtree_vs_linear(repeat=3 if quick else 7)
    ticks = {str(n): tick_ms(n, ticks=5 if quick else 30) for n in (10, 50, 200)}
    ref50 = reference_tick_ms(50, ticks=2 if quick else 5)
    return {
        "kdtree_speedup": kd["kdtree_speedup"],
        "tick_ms": ticks,
        "reference_speedup_50": ref50 / ticks["50"],
        "reference_tick_ms_50": ref50,
        "kdtree": kd,
        "quick": quick,
    }


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "core",
        help="K-D tree vs linear search; tick cost at 10/50/200 vehicles vs the paper's algorithms",
    )
    add_json_argument(p)
    p.add_argument("--quick", action="store_true", help="fewer repetitions (for tests)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print_result(measure(quick=args.quick), args.json)
    return 0
