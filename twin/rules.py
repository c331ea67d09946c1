"""The rules of the road of a twin site, from its SUMO network, along its built path map.

For every pair of manoeuvres of a zone that cross or merge (:class:`vtwin.twin.scenario.
ConflictPair`), who yields comes from the junction's ``<request>`` response bits (read by
:class:`vtwin.twin.network.Junction`, indexed here, not with sumolib's ``forbids``); each
manoeuvre's stop line is the end of its approach lane, and its signal link the connection's
``tl``/``linkIndex``. Points are moved onto the *built* paths (the ones the tracker associates
with), so every arc length is along the map the services load.
"""

from __future__ import annotations

import numpy as np

from vtwin.common.paths import PathMap
from vtwin.common.rules import PathConflict, PathLink, SiteRules
from vtwin.twin.scenario import ConflictPair, TwinWorld

__all__ = ["derive_rules"]


def _yields(world: TwinWorld, c: ConflictPair) -> str | None:
    if c.link_a is None or c.link_b is None or not c.node:
        return c.yields()
    jn = world.net.junctions.get(c.node)
    i, j = c.link_a.junction_index, c.link_b.junction_index
    if jn is None or i is None or j is None or not jn.requests:
        return c.yields()
    a, b = jn.must_yield(i, j), jn.must_yield(j, i)
    if a == b:
        return None
    return "a" if a else "b"


def derive_rules(world: TwinWorld, path_map: PathMap, traversals: int = 0) -> SiteRules:
    """The rules of ``world`` along ``path_map`` (paths named by manoeuvre id); each path's
    ``turn_counts`` entry is ``traversals`` (the drives path building made of it)."""
    built = {p.id: p for p in path_map.paths}
    links: dict[str, tuple[PathLink, ...]] = {}
    for m in world.layout.manoeuvres:
        if m.id not in built:
            continue
        out = []
        for node, link in world._links(m).items():
            lane = world.net.edges[link.from_edge].lanes[link.from_lane]
            stop = built[m.id].arc_of(lane.shape[-1])
            out.append(PathLink(node, stop, link.tl, link.link_index))
        links[m.id] = tuple(out)
    conflicts = []
    for c in world.conflicts:
        if c.a not in built or c.b not in built:
            continue
        pa = world.paths[c.a].at(np.array([c.s_a]))[0]
        pb = world.paths[c.b].at(np.array([c.s_b]))[0]
        conflicts.append(
            PathConflict(
                c.a,
                c.b,
                "merging" if c.merging else "crossing",
                built[c.a].arc_of(pa),
                built[c.b].arc_of(pb),
                c.node,
                _yields(world, c),
            )
        )
    counts = {p: float(traversals) for p in built} if traversals else {}
    return SiteRules(tuple(conflicts), links, counts)
