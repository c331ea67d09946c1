"""Rules of the road from a SUMO network: request bits indexed as SUMO does, stop lines and
signal links along the built paths."""

from __future__ import annotations

import pytest

from vtwin.common.conflicts import path_conflicts
from vtwin.common.paths import PathMap
from vtwin.twin.layout import TwinLayout, default_zones, manoeuvres
from vtwin.twin.network import Network, build_default_network
from vtwin.twin.rules import derive_rules
from vtwin.twin.scenario import TwinWorld


@pytest.fixture(scope="module")
def town(tmp_path_factory: pytest.TempPathFactory) -> Network:
    return Network.load(build_default_network(tmp_path_factory.mktemp("net")))


@pytest.fixture(scope="module")
def world(town: Network) -> TwinWorld:
    zones = default_zones(town)
    layout = TwinLayout(
        net_file=str(town.file),
        zones=tuple(zones),
        cameras=(),
        manoeuvres=tuple(m for z in zones for m in manoeuvres(town, z)),
    )
    world = TwinWorld.build(town, layout)
    return world


def test_junction_indices_follow_incoming_lanes_and_match_the_signal_links(town: Network) -> None:
    a = town.junctions["A"]
    at_a = [c for c in town.connections if town.node_of(c).id == "A"]
    assert sorted(c.junction_index for c in at_a) == list(range(len(a.requests)))
    for c in at_a:  # our town's signal indexes its links as the junction does
        assert c.junction_index == c.link_index


def test_request_bits_read_right_to_left(town: Network) -> None:
    a = town.junctions["A"]
    # The left turn from B yields to the opposing straight and to the right turn into its
    # exit (checked by hand against town.net.xml, see docs/risk.md).
    assert a.must_yield(2, 6) and a.must_yield(2, 7)
    assert not a.must_yield(6, 2)
    assert a.are_foes(0, 4) and a.are_foes(0, 8)
    assert not a.must_yield(99, 0) and not a.are_foes(0, 99)


def test_sumolib_agrees_on_every_junction_index(town: Network) -> None:
    sumolib = pytest.importorskip("sumolib")
    net = sumolib.net.readNet(str(town.file), withInternal=True)
    for c in town.connections:
        edge = net.getEdge(c.from_edge)
        for sc in edge.getLane(c.from_lane).getOutgoing():
            if sc.getTo().getID() == c.to_edge and sc.getToLane().getIndex() == c.to_lane:
                assert edge.getToNode().getLinkIndex(sc) == c.junction_index


def test_rules_name_who_yields_and_lie_along_the_built_paths(world: TwinWorld) -> None:
    # The true centre lines stand in for built paths here (same ids, same geometry).
    pmap = PathMap(list(world.paths.values()))
    rules = derive_rules(world, pmap, traversals=5)
    assert rules.conflicts and set(rules.turn_counts.values()) == {5.0}
    for c in rules.conflicts:
        assert c.kind in ("crossing", "merging")
        for pid, s in ((c.a, c.s_a), (c.b, c.s_b)):
            path = pmap.paths[pmap.index_of[pid]]
            assert -1.0 <= s <= path.length + 1.0
            link = rules.link(pid, c.node)
            assert link is not None and link.stop_s <= s + 1e-6  # the line comes first
    # At the signalised junction A every path has its signal link.
    at_a = [ln for lns in rules.links.values() for ln in lns if ln.node == "A"]
    assert at_a and all(ln.tls == "A" and ln.link is not None for ln in at_a)
    # A left turn at A yields to the opposing straight by the request bits.
    lefts = [c for c in rules.conflicts if c.node == "A" and c.yields is not None]
    assert lefts


def test_conflicts_from_geometry_agree_with_the_network(world: TwinWorld) -> None:
    """What a real site gets without a network (conflict points from the paths' geometry)
    against what the twin derives from SUMO's junctions: every conflict found, its points
    within 2 m on each path, the kind the same on nearly all."""
    pmap = PathMap(list(world.paths.values()))
    geo = {frozenset((c.a, c.b)): c for c in path_conflicts(pmap)}
    derived = derive_rules(world, pmap).conflicts
    assert len(derived) > 40
    same_kind = 0
    for c in derived:
        g = geo[frozenset((c.a, c.b))]
        g = g if g.a == c.a else g.swapped()
        assert abs(g.s_a - c.s_a) <= 2.0 and abs(g.s_b - c.s_b) <= 2.0, (c, g)
        same_kind += g.kind == c.kind
    assert same_kind >= 0.95 * len(derived)
    assert len(geo) <= len(derived) + 2  # little the network does not call a conflict
