"""Path maps: routes built from observed traversals (Alg. 1) and K-D tree association (Alg. 2).

A *path* is one route through the site (e.g. "south approach, turn left"), stored as points
evenly spaced by arc length in the direction of travel. A :class:`PathMap` holds all paths of a
site, one K-D tree per path, and answers batch association queries.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path as FilePath
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from vtwin.common.geometry import (
    as_points,
    cumulative_arc_length,
    point_at_arc,
    resample_polyline,
    tangent_at_arc,
)
from vtwin.common.rules import SiteRules

__all__ = [
    "PATHS_FORMAT",
    "PATHS_VERSION",
    "Association",
    "PathMap",
    "PathMapError",
    "RoutePath",
    "build_path",
]

PATHS_FORMAT = "vtwin-paths"
PATHS_VERSION = 1
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class PathMapError(ValueError):
    """A paths file or path definition is malformed; the message names the file and problem."""


@dataclass(frozen=True)
class RoutePath:
    """One route: ``points`` ``(N, 2) float64`` metres, in driving order, N >= 2."""

    id: str
    points: FloatArray
    arc: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = as_points(self.points, f"path {self.id!r} points")
        if len(pts) < 2:
            raise ValueError(f"path {self.id!r} needs >= 2 points, got {len(pts)}")
        arc = cumulative_arc_length(pts)
        if np.any(np.diff(arc) <= 0):
            raise ValueError(f"path {self.id!r} has repeated consecutive points")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "arc", arc)

    @property
    def length(self) -> float:
        """Length in metres."""
        return float(self.arc[-1])

    def at(self, s: ArrayLike) -> FloatArray:
        """Positions at arc lengths ``s`` (extrapolated straight past the ends)."""
        return point_at_arc(self.points, self.arc, s)

    def tangent(self, s: ArrayLike) -> FloatArray:
        """Unit driving direction at arc lengths ``s``."""
        return tangent_at_arc(self.points, self.arc, s)

    def arc_of(self, xy: ArrayLike) -> float:
        """Arc length of the point of the path nearest ``xy`` (extended straight past its
        ends, so a stop line before the first point gets a negative arc length)."""
        q = np.asarray(xy, dtype=np.float64).reshape(2)
        i = int(np.argmin(np.hypot(*(self.points - q).T)))
        if i == 0 or i == len(self.points) - 1:
            t = self.tangent(np.array([self.arc[i]]))[0]
            return float(self.arc[i] + np.dot(q - self.points[i], t))
        return float(self.arc[i])


@dataclass(frozen=True)
class Association:
    """Every (detection, path) pair within ``D_path``, struct of arrays, each ``(K,)``.

    Attributes:
        det: index of the query point.
        path: index of the path in the :class:`PathMap`.
        index: index of the nearest point on that path.
        dist: distance to it, metres.
        arc: arc length of that point along the path, metres.
    """

    det: IntArray
    path: IntArray
    index: IntArray
    dist: FloatArray
    arc: FloatArray

    def __post_init__(self) -> None:
        n = len(self.det)
        for name in ("path", "index", "dist", "arc"):
            got = len(getattr(self, name))
            if got != n:
                raise ValueError(f"Association.{name} has {got} rows, expected {n}")

    def __len__(self) -> int:
        return len(self.det)


class PathMap:
    """All paths of a site, with one cached K-D tree over every path's points (built once,
    reused every tick)."""

    def __init__(
        self, paths: Sequence[RoutePath], spacing: float = 0.25, rules: SiteRules | None = None
    ) -> None:
        """``rules``: the site's rules of the road along these paths (optional)."""
        ids = [p.id for p in paths]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise ValueError(f"duplicate path ids: {dup}")
        self.paths: tuple[RoutePath, ...] = tuple(paths)
        self.spacing = float(spacing)
        self.rules = rules if rules is not None else SiteRules()
        self.index_of: dict[str, int] = {p.id: k for k, p in enumerate(self.paths)}
        pts = [p.points for p in self.paths]
        # One tree for all paths: a tick's centroids make one query, not one per path.
        self._tree = cKDTree(np.vstack(pts)) if pts else None
        self._point_path = np.repeat(np.arange(len(pts)), [len(q) for q in pts])
        self._point_index = np.concatenate([np.arange(len(q)) for q in pts]) if pts else None
        self._points_per_path = np.array([len(q) for q in pts], dtype=np.int64)
        self._offset = np.cumsum(self._points_per_path) - self._points_per_path
        self._arc_all = np.concatenate([q.arc for q in self.paths]) if pts else np.zeros(0)
        # Every path's arc lengths on one increasing axis (each path starts a metre past the
        # last one's end), so one interpolation finds positions on any paths at once.
        lengths = np.array([q.length for q in self.paths])
        self._lengths = lengths
        self._start = np.cumsum(lengths + 1.0) - (lengths + 1.0)
        self._arc_line = self._arc_all + np.repeat(self._start, self._points_per_path)
        self._points_all = np.vstack(pts) if pts else np.zeros((0, 2))
        # Per path, its first and last point and the driving direction there: (P, end, 2, 2).
        self._end_rays = np.array(
            [
                [[q.points[0], d0], [q.points[-1], d1]]
                for q in self.paths
                for d0, d1 in [q.tangent([0.0, q.length])]
            ]
        ).reshape(-1, 2, 2, 2)
        self.bounds = (
            np.vstack(pts).min(axis=0) if pts else np.zeros(2),
            np.vstack(pts).max(axis=0) if pts else np.zeros(2),
        )

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def ids(self) -> list[str]:
        """Path ids, in map order."""
        return [p.id for p in self.paths]

    def positions(self, path: ArrayLike, s: ArrayLike) -> FloatArray:
        """Positions at arc lengths ``s`` ``(H, T)`` along the paths ``path`` ``(H,)`` (map
        indices), ``(H, T, 2)``: :meth:`RoutePath.at` for many paths in one interpolation
        (extrapolated straight past either end, as it does)."""
        p = np.asarray(path, dtype=np.int64).reshape(-1)
        arc = np.asarray(s, dtype=np.float64)
        if not len(p):
            return np.zeros((0, *arc.shape[1:2], 2))
        arc = arc.reshape(len(p), -1)
        lo, hi = self._start[p][:, None], self._lengths[p][:, None]
        q = np.clip(arc, 0.0, hi) + lo
        out = np.stack(
            [np.interp(q, self._arc_line, self._points_all[:, k]) for k in (0, 1)], axis=-1
        )
        rows = np.broadcast_to(p[:, None], arc.shape)
        for end, off, beyond in ((0, arc, arc < 0.0), (1, arc - hi, arc > hi)):
            if beyond.any():
                ray = self._end_rays[rows[beyond], end]
                out[beyond] = ray[:, 0] + off[beyond][:, None] * ray[:, 1]
        return out

    def associate(self, centroids: ArrayLike, d_path: float) -> Association:
        """Alg. 2 for a batch: every path whose nearest point is within ``d_path`` of a centroid.

        Args:
            centroids: ``(M, 2)`` metres.
            d_path: association radius, metres (> 0).

        Returns:
            An :class:`Association` sorted by (det, path).
        """
        if not d_path > 0:
            raise ValueError(f"d_path must be > 0, got {d_path!r}")
        c = np.asarray(centroids, dtype=np.float64).reshape(-1, 2)
        e = np.zeros(0, dtype=np.int64)
        if self._tree is None or not len(c):
            return Association(e, e.copy(), e.copy(), np.zeros(0), np.zeros(0))
        near = self._tree.query_ball_point(c, d_path)
        counts = np.fromiter((len(n) for n in near), dtype=np.int64, count=len(c))
        if not counts.sum():
            return Association(e, e.copy(), e.copy(), np.zeros(0), np.zeros(0))
        det = np.repeat(np.arange(len(c)), counts)
        point = np.fromiter(chain.from_iterable(near), dtype=np.int64, count=int(counts.sum()))
        dist = np.hypot(*(self._tree.data[point] - c[det]).T)
        path = self._point_path[point]
        # Each path's nearest point to each centroid (ties: the lower point index).
        assert self._point_index is not None
        index = self._point_index[point]
        order = np.lexsort((index, dist, path, det))
        det, path, index, dist = det[order], path[order], index[order], dist[order]
        first = np.ones(len(det), dtype=bool)
        first[1:] = (det[1:] != det[:-1]) | (path[1:] != path[:-1])
        det, path, index, dist = det[first], path[first], index[first], dist[first]
        return Association(
            det=det, path=path, index=index, dist=dist, arc=self._arcs(path, index, c[det])
        )

    def _arcs(self, path: IntArray, i: IntArray, c: FloatArray) -> FloatArray:
        """Arc length of each ``c`` projected on its path ``path`` next to that path's nearest
        point ``i``: the point's own arc length moved along the local direction, up to the
        neighbouring points (the nearest point's alone steps by the path's spacing, which
        quantised speeds and accelerations). Rows of any paths at once."""
        assert self._tree is not None
        n = self._points_per_path[path]
        base = self._offset[path]
        g, lo, hi = base + i, base + np.maximum(i - 1, 0), base + np.minimum(i + 1, n - 1)
        pts = self._tree.data
        tan = pts[hi] - pts[lo]
        tan /= np.maximum(np.hypot(tan[:, 0], tan[:, 1]), 1e-12)[:, None]
        along = np.einsum("ij,ij->i", c - pts[g], tan)
        along = np.clip(
            along, self._arc_all[lo] - self._arc_all[g], self._arc_all[hi] - self._arc_all[g]
        )
        return np.asarray(self._arc_all[g] + along, dtype=np.float64)

    # ---- persistence -------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The versioned JSON document for this map (``rules`` only where the map has some)."""
        doc: dict[str, Any] = {
            "format": PATHS_FORMAT,
            "version": PATHS_VERSION,
            "spacing": self.spacing,
            "paths": [{"id": p.id, "points": np.round(p.points, 4).tolist()} for p in self.paths],
        }
        if self.rules or self.rules.turn_counts:
            doc["rules"] = self.rules.to_dict()
        return doc

    def with_rules(self, rules: SiteRules) -> PathMap:
        """The same paths with other rules."""
        return PathMap(self.paths, self.spacing, rules)

    def save(self, file: str | FilePath) -> None:
        """Write all paths to one JSON file."""
        FilePath(file).write_text(json.dumps(self.to_dict(), separators=(",", ":")))

    @classmethod
    def from_dict(cls, doc: Any, where: str = "<paths>") -> PathMap:
        """Parse a document made by :meth:`to_dict`; errors name ``where`` and the problem."""
        if not isinstance(doc, Mapping):
            raise PathMapError(f"{where}: top level must be an object, got {type(doc).__name__}")
        unknown = set(doc) - {"format", "version", "spacing", "paths", "rules"}
        if unknown:
            raise PathMapError(f"{where}: unknown keys {sorted(unknown)}")
        if doc.get("format") != PATHS_FORMAT:
            raise PathMapError(
                f"{where}: 'format' must be {PATHS_FORMAT!r}, got {doc.get('format')!r}"
            )
        if doc.get("version") != PATHS_VERSION:
            raise PathMapError(
                f"{where}: unsupported 'version' {doc.get('version')!r} "
                f"(this build reads {PATHS_VERSION})"
            )
        spacing = doc.get("spacing", 0.25)
        if not isinstance(spacing, int | float) or isinstance(spacing, bool) or not spacing > 0:
            raise PathMapError(f"{where}: 'spacing' must be a positive number, got {spacing!r}")
        raw = doc.get("paths")
        if not isinstance(raw, list):
            raise PathMapError(f"{where}: 'paths' must be a list")
        paths = []
        for k, item in enumerate(raw):
            if not isinstance(item, Mapping) or set(item) != {"id", "points"}:
                raise PathMapError(f"{where}: paths[{k}] must be an object with 'id' and 'points'")
            pid = item["id"]
            if not isinstance(pid, str) or not pid:
                raise PathMapError(f"{where}: paths[{k}].id must be a non-empty string")
            try:
                paths.append(RoutePath(pid, np.asarray(item["points"], dtype=np.float64)))
            except (ValueError, TypeError) as exc:
                raise PathMapError(f"{where}: paths[{k}] ({pid!r}): {exc}") from None
        try:
            rules = SiteRules.from_dict(doc.get("rules", {}), {p.id for p in paths})
            return cls(paths, spacing=float(spacing), rules=rules)
        except ValueError as exc:
            raise PathMapError(f"{where}: {exc}") from None

    @classmethod
    def load(cls, file: str | FilePath) -> PathMap:
        """Read a paths file; a missing or malformed file raises :class:`PathMapError`."""
        try:
            text = FilePath(file).read_text()
        except OSError as exc:
            raise PathMapError(f"{file}: cannot read paths file: {exc.strerror}") from None
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise PathMapError(f"{file}: not valid JSON: {exc}") from None
        return cls.from_dict(doc, str(file))


def build_path(
    path_id: str,
    traversals: Sequence[ArrayLike],
    spacing: float = 0.25,
    smooth_m: float = 1.0,
    extend_m: float = 15.0,
) -> RoutePath:
    """Alg. 1: fuse several traversals of one route into an evenly resampled path.

    Each traversal is the time-ordered sequence of ground-plane centroids of a vehicle driving
    the route once; runs may differ in speed, sampling rate, lateral offset, coverage and noise.
    The points of all runs are ordered along the route by projection onto a reference curve
    (the longest run, smoothed and extended along its end tangents so runs that were seen
    further out still count), fused by averaging per arc-length bin, smoothed with a Gaussian of
    ``smooth_m`` metres along the route, and resampled every ``spacing`` metres. Two passes: the
    second projects onto the fused curve of the first.

    Args:
        path_id: stable name of the route.
        traversals: each ``(M_i, 2)`` metres, in driving order, M_i >= 2.
        spacing: output spacing along the route, metres.
        smooth_m: smoothing scale along the route, metres (0 turns smoothing off).
        extend_m: how far past the reference run's ends other runs may extend the path.

    Returns:
        The fused :class:`RoutePath`.
    """
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0, got {spacing!r}")
    if smooth_m < 0:
        raise ValueError(f"smooth_m must be >= 0, got {smooth_m!r}")
    runs = [as_points(t, f"traversal {k} of {path_id!r}") for k, t in enumerate(traversals)]
    runs = [r for r in runs if len(r) >= 2]
    if not runs:
        raise ValueError(f"path {path_id!r}: no traversal with >= 2 points")
    lengths = [cumulative_arc_length(r)[-1] for r in runs]
    ref = _smooth_run(runs[int(np.argmax(lengths))], spacing, smooth_m)
    for _ in range(2):
        ref = _fuse(ref, runs, spacing, smooth_m, extend_m)
    return RoutePath(path_id, resample_polyline(ref, spacing))


def _smooth_run(run: FloatArray, spacing: float, smooth_m: float) -> FloatArray:
    return _smooth_curve(resample_polyline(run, spacing), smooth_m / spacing)


def _smooth_curve(curve: FloatArray, sigma: float) -> FloatArray:
    """Gaussian smoothing along a curve that keeps its endpoints and straight ends straight.

    Padding by point reflection through each endpoint (2*p0 - p_k) instead of repeating it:
    repeating would pull the ends inward by about half a sigma.
    """
    if sigma <= 0 or len(curve) < 4:
        return curve
    w = min(int(4 * sigma + 0.5), len(curve) - 1)
    head = 2 * curve[0] - curve[1 : w + 1][::-1]
    tail = 2 * curve[-1] - curve[-w - 1 : -1][::-1]
    padded = np.vstack([head, curve, tail])
    out = gaussian_filter1d(padded, sigma, axis=0, mode="nearest")[w : w + len(curve)]
    return np.asarray(out, dtype=np.float64)


def _fuse(
    ref: FloatArray, runs: Sequence[FloatArray], spacing: float, smooth_m: float, extend_m: float
) -> FloatArray:
    arc = cumulative_arc_length(ref)
    margin = extend_m
    ext = point_at_arc(ref, arc, np.arange(-margin, arc[-1] + margin + spacing / 2, spacing / 2))
    ext_arc = cumulative_arc_length(ext) - margin
    projected = []
    for run in runs:
        s = ext_arc[cKDTree(ext).query(run)[1]]
        # A run is time-ordered: its arc coordinate never goes back (guards against loops).
        s = np.maximum.accumulate(s)
        first = np.concatenate([[True], np.diff(s) > 0])
        if first.sum() >= 2:
            projected.append((s[first], run[first]))
    if not projected:
        return ref
    # Each run is interpolated onto one arc-length grid over its own coverage, then the runs
    # are averaged point by point, so a run sampled densely counts no more than a sparse one.
    lo = min(float(s[0]) for s, _ in projected)
    hi = max(float(s[-1]) for s, _ in projected)
    grid = np.arange(lo, hi + spacing / 2, spacing)
    total = np.zeros((len(grid), 2))
    count = np.zeros(len(grid))
    for s, pts in projected:
        inside = (grid >= s[0]) & (grid <= s[-1])
        for d in range(2):
            total[inside, d] += np.interp(grid[inside], s, pts[:, d])
        count[inside] += 1
    filled = count > 0
    curve = total[filled] / count[filled, None]
    curve = _smooth_curve(curve, smooth_m / spacing)
    keep = np.concatenate([[True], np.any(np.diff(curve, axis=0) != 0, axis=1)])
    return np.asarray(curve[keep], dtype=np.float64)
