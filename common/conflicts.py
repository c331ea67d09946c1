"""Where the paths of a path map meet, from their geometry alone, and the rules of a junction
written by hand for a real site (the site file's ``rules``: who gives way to whom, stop lines
and signal links), turned into the :class:`vtwin.common.rules.SiteRules` the risk model uses.

A twin site's rules come from its SUMO network (:mod:`vtwin.twin.rules`); a real junction has no
network, so its conflict points are found here: two paths *cross* where they come within
``near_m`` of each other at an angle and part again, and *merge* where they come together and
stay together to the end of one of them. Paths that start together (one approach lane) and part
are a diverge, not a conflict; following on one path is the rear-end rule's business.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from vtwin.common.paths import PathMap, RoutePath
from vtwin.common.rules import PathConflict, PathLink, RulesError, SiteRules

__all__ = ["JunctionRules", "StopLine", "path_conflicts", "rules_from_hand"]

NEAR_M = 1.0  # two paths this close are on one spot of road
MERGE_DEG = 30.0  # meeting at less than this: a merge (at more: a crossing)
STEP_M = 0.25  # paths are compared at points this far apart


@dataclass(frozen=True)
class StopLine:
    """Where a path must stop when it must: ``at`` a point in the site frame (metres) or
    ``s`` an arc length along the path; ``tls``/``link``: its letter in a signal feed."""

    path: str
    at: tuple[float, float] | None = None
    s: float | None = None
    tls: str | None = None
    link: int | None = None


@dataclass(frozen=True)
class JunctionRules:
    """One junction's rules as a person writes them: ``yields[p]`` are the paths ``p`` gives
    way to where they meet (paths that meet and are named by neither are equals: a signal may
    still decide), and the stop lines."""

    id: str
    yields: Mapping[str, Sequence[str]]
    stop_lines: Sequence[StopLine] = ()


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, end)`` index ranges where ``mask`` is true."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


@dataclass(frozen=True)
class _Dense:
    """A path sampled every ``STEP_M`` (however sparse its own points), with a tree."""

    path: RoutePath
    arc: np.ndarray
    points: np.ndarray
    tree: cKDTree

    @classmethod
    def of(cls, path: RoutePath) -> _Dense:
        arc = np.append(np.arange(0.0, path.length, STEP_M), path.length)
        pts = path.at(arc)
        return cls(path, arc, pts, cKDTree(pts))


def _meeting(a: _Dense, b: _Dense, near_m: float) -> PathConflict | None:
    """The first place along ``a`` where it meets ``b``, seen from ``a`` (None: they do not).
    The conflict point on each is where it first comes within ``near_m`` of the other: where
    two vehicles could first touch, however shallow the angle they meet at."""
    d, j = b.tree.query(a.points)
    d_b, _ = a.tree.query(b.points)
    runs_b = _runs(d_b < near_m)
    for i0, i1 in _runs(d < near_m):
        j0 = int(j[i0])
        k = i0 + int(np.argmin(d[i0:i1]))
        jk = int(j[k])
        ta = a.path.tangent(a.arc[k : k + 1])[0]
        tb = b.path.tangent(b.arc[jk : jk + 1])[0]
        cos = float(np.dot(ta, tb))
        shallow = np.degrees(np.arccos(np.clip(abs(cos), 0.0, 1.0))) < MERGE_DEG
        if shallow and (cos < 0 or i0 == 0 or j0 == 0):
            # Side by side in opposite directions, or one starts on the other: they part
            # (a diverge) or one goes on where the other ends (the next zone's path).
            continue
        # b's own first point of this meeting (its run that holds b's point nearest a's).
        jb = next((r0 for r0, r1 in runs_b if r0 <= jk < r1), jk)
        merging = shallow and (i1 == len(a.arc) or int(j[i1 - 1]) == len(b.arc) - 1)
        kind = "merging" if merging else "crossing"
        return PathConflict(a.path.id, b.path.id, kind, float(a.arc[i0]), float(b.arc[jb]))
    return None


def path_conflicts(path_map: PathMap, near_m: float = NEAR_M) -> list[PathConflict]:
    """Every pair of paths that cross or merge, with the conflict point's arc length along
    each (``node`` and ``yields`` unset)."""
    dense = [_Dense.of(p) for p in path_map.paths]
    out = []
    for x in range(len(dense)):
        for y in range(x + 1, len(dense)):
            c = _meeting(dense[x], dense[y], near_m)
            if c is None:
                swapped = _meeting(dense[y], dense[x], near_m)
                c = swapped.swapped() if swapped is not None else None
            if c is not None:
                out.append(c)
    return out


def rules_from_hand(
    path_map: PathMap, junctions: Sequence[JunctionRules], near_m: float = NEAR_M
) -> SiteRules:
    """The rules of hand-written ``junctions`` along ``path_map``: every geometric conflict,
    placed at the junction that names either path (that names both, if one does), yielding as
    written; stop lines as arc lengths. The path map's ``turn_counts`` are kept."""
    ids = set(path_map.ids)
    built = {p.id: p for p in path_map.paths}

    def known(p: str, where: str) -> str:
        if p not in ids:
            raise RulesError(
                f"rules: {where} names path {p!r}, which the path map does not have "
                f"(it has {', '.join(sorted(ids)) or 'none'})"
            )
        return p

    named: dict[str, list[str]] = {}  # path -> junctions naming it, in file order
    gives_way: dict[tuple[str, str], str] = {}  # (path, path it yields to) -> junction
    links: dict[str, list[PathLink]] = {}
    for jn in junctions:
        for p, foes in jn.yields.items():
            named.setdefault(known(p, f"{jn.id}.yields"), []).append(jn.id)
            for f in foes:
                named.setdefault(known(f, f"{jn.id}.yields[{p!r}]"), []).append(jn.id)
                if (f, p) in gives_way:
                    raise RulesError(f"rules: {p!r} and {f!r} cannot both give way to the other")
                gives_way[(p, f)] = jn.id
        for ln in jn.stop_lines:
            path = built[known(ln.path, f"{jn.id}.stop_lines")]
            named.setdefault(ln.path, []).append(jn.id)
            if (ln.at is None) == (ln.s is None):
                raise RulesError(f"rules: {jn.id}: stop line of {ln.path!r}: give 'at' or 's'")
            if (ln.tls is None) != (ln.link is None):
                raise RulesError(f"rules: {jn.id}: stop line of {ln.path!r}: 'tls' needs 'link'")
            s = ln.s if ln.s is not None else path.arc_of(np.asarray(ln.at, dtype=np.float64))
            links.setdefault(ln.path, []).append(PathLink(jn.id, float(s), ln.tls, ln.link))
    conflicts = []
    for c in path_conflicts(path_map, near_m):
        na, nb = named.get(c.a, []), named.get(c.b, [])
        both = [j for j in na if j in nb]
        node = (both or na or nb or [""])[0]
        yields = "a" if (c.a, c.b) in gives_way else "b" if (c.b, c.a) in gives_way else None
        conflicts.append(PathConflict(c.a, c.b, c.kind, c.s_a, c.s_b, node, yields))
    listed = {frozenset((c.a, c.b)) for c in conflicts}
    for (p, f), jn_id in gives_way.items():
        if frozenset((p, f)) not in listed:
            raise RulesError(
                f"rules: {jn_id}: {p!r} gives way to {f!r}, but the two paths do not meet "
                f"(nowhere within {near_m:g} m of each other)"
            )
    counts = path_map.rules.turn_counts
    return SiteRules(tuple(conflicts), {p: tuple(v) for p, v in links.items()}, dict(counts))
