"""Scenarios: background traffic plus one conflict of a chosen kind, simulated, checked, recorded.

Kinds (:data:`KINDS`), each as a collision or as its near miss:

* ``rear-end``: a leader brakes hard to a stop before a junction; its follower, distracted,
  keeps its speed for a while (SUMO's gap keeping off) and brakes too late (collision) or
  late but hard enough, at least 4 m/s^2 (near miss).
* ``red-light``: at a signalised junction a driver enters on red (red-light and right-of-way
  checks off) into crossing traffic that has green (collision), or clears the conflict point
  1-2 s before the other arrives (near miss).
* ``failure-to-yield``: a driver on a link that must yield (a minor road, a permissive left
  turn) pulls out in front of a priority vehicle (right-of-way check off).
* ``merge``: a driver on a merging link forces its way in beside a vehicle on the through
  lane (a sideswipe), or merges 1-2 s ahead of it.
* ``scripted``: the original kind: both drivers hold a constant speed with every check off,
  timed to meet at a crossing or merge (or pass 1.2-2.5 s apart), with tight followers in
  safe scenarios.

Every vehicle enters and leaves the network out of every camera's view: its route is run on
before and after its manoeuvres (:meth:`TwinWorld.through`), as a real road's traffic comes
from and goes to beyond the cameras.

Only the offender's behaviour changes (its phases turn off the one check it fails); the other
driver is an ordinary SUMO driver who holds its speed until 2 s before the conflict and then
reacts as SUMO's driver model does. Background drivers are SUMO's (``drivers="perfect"``) or
each drawn with its own imperfection, reaction time, speed factor and impatience
(``drivers="varied"``, :func:`draw_driver`).

Every collision is confirmed by a footprint-overlap test (SUMO misses some follow-on crashes
and reports others several times), deduplicated by pair; a collision scenario must hold a
confirmed collision of the conflict pair seen by a camera during the recording (and, for
``red-light``, with the offender's signal red when it entered), a safe one none at all; a
conflict driver held up on its lead-in by more than it can make up before the conflict
(``traffic.CATCH_UP``) is not the conflict planned either and, for the new kinds, the
near miss it was planned to be; else the scenario is drawn again with the next seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vtwin.common.evaluation import min_time_to_collision
from vtwin.common.geometry import PinholeCamera, cumulative_arc_length, point_at_arc
from vtwin.common.paths import RoutePath
from vtwin.twin.layout import Manoeuvre, TwinLayout, Zone
from vtwin.twin.network import Connection, Network
from vtwin.twin.traffic import (
    CAREFUL,
    CATCH_UP,
    IGNORE_FOES_INSIDE,
    RED_LIGHT,
    RIGHT_OF_WAY,
    SAFE_SPEED,
    TYPE_BY_ID,
    VEHICLE_TYPES,
    DriverProfile,
    Phase,
    SimResult,
    VehicleSpec,
    conflict_points,
    manoeuvre_path,
    run_sumo,
)
from vtwin.twin.truth import (
    CollisionEvent,
    ScenarioTruth,
    VehicleInfo,
    contact_radius,
    footprint,
    footprints_overlap,
    overlap_point,
)

__all__ = [
    "DRIVERS",
    "KINDS",
    "ConflictPair",
    "ScenarioPlan",
    "TwinWorld",
    "describe_conflict",
    "draw_driver",
    "simulate_scenario",
]

FloatArray = NDArray[np.float64]
PREROLL_S = 45.0  # SUMO runs this long first; vehicles enter the network from then on
BACKGROUND_S = 20.0  # background drivers reach their manoeuvre from this long before t = 0
LEAD_EDGES = 6  # at most this many edges run on before or after a manoeuvre
KINDS = ("rear-end", "red-light", "failure-to-yield", "merge", "scripted")
DRIVERS = ("varied", "perfect")
HARD_BRAKING = 4.0  # m/s^2: a rear-end near miss brakes at least this hard
REACT_S = 2.0  # the other driver holds its speed until this long before the conflict


@dataclass(frozen=True)
class ConflictPair:
    """Two manoeuvres of one zone whose centre lines cross or merge, and where (arc lengths).

    ``merging``: both leave by the same edge. ``node``: the junction where they meet;
    ``link_a``/``link_b``: each one's connection there (its right of way and signal link).
    """

    zone: str
    a: str
    b: str
    s_a: float
    s_b: float
    merging: bool = False
    node: str = ""
    link_a: Connection | None = None
    link_b: Connection | None = None

    def yields(self) -> str | None:
        """Which of ``"a"``/``"b"`` must yield to the other by the junction's priorities
        (signals aside), or None when neither does."""
        if self.link_a is None or self.link_b is None:
            return None
        major = {"M", "O"}
        a_major, b_major = self.link_a.state in major, self.link_b.state in major
        if a_major == b_major:
            return None
        return "b" if a_major else "a"


@dataclass
class TwinWorld:
    """The network, layout and derived geometry a suite is generated from."""

    net: Network
    layout: TwinLayout
    paths: dict[str, RoutePath] = field(default_factory=dict)
    conflicts: list[ConflictPair] = field(default_factory=list)

    @classmethod
    def build(cls, net: Network, layout: TwinLayout) -> TwinWorld:
        world = cls(net, layout)
        world.paths = {m.id: manoeuvre_path(net, m) for m in layout.manoeuvres}
        zones = {z.id: z for z in layout.zones}
        by_zone: dict[str, list[Manoeuvre]] = {}
        for m in layout.manoeuvres:
            by_zone.setdefault(m.zone, []).append(m)
        for zid, ms in sorted(by_zone.items()):
            z = zones[zid]
            for i, ma in enumerate(ms):
                for mb in ms[i + 1 :]:
                    hit = conflict_points(
                        world.paths[ma.id], world.paths[mb.id], z.center, z.radius
                    )
                    if hit is not None:
                        world.conflicts.append(world._pair(zid, ma, mb, hit))
        if not world.conflicts:
            raise ValueError(f"{net.file}: no crossing or merging manoeuvres in any zone")
        return world

    def zone(self, zid: str) -> Zone:
        return next(z for z in self.layout.zones if z.id == zid)

    @cached_property
    def _predecessors(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for c in self.net.connections:
            if c.from_edge not in out.setdefault(c.to_edge, []):
                out[c.to_edge].append(c.from_edge)
        return out

    @cached_property
    def _views(self) -> dict[str, tuple[bool, bool, float]]:
        """Per edge: whether its start and its end lie out of every camera's view (a
        vehicle's length of it, at the image's very border), and how many metres of it some
        camera sees (sampled every metre)."""
        cams = [c.model for c in self.layout.cameras]
        out = {}
        for eid, edge in self.net.edges.items():
            shape = edge.shape
            arc = cumulative_arc_length(shape)
            s = np.concatenate([[0.0, 10.0, arc[-1] - 10.0], np.arange(0.5, arc[-1], 1.0)])
            xy = point_at_arc(shape, arc, np.clip(s, 0.0, arc[-1]))
            seen = np.array([_seen(cams, (float(x), float(y)), 0.0) for x, y in xy])
            at_start = not (seen[0] or seen[1])
            at_end = not (seen[2] or _seen(cams, tuple(shape[-1]), 0.0))
            out[eid] = (at_start, at_end, float(seen[3:].sum()))
        return out

    @property
    def out_of_view(self) -> dict[str, tuple[bool, bool]]:
        """Per edge: whether its start and its end lie out of every camera's view."""
        return {e: v[:2] for e, v in self._views.items()}

    def metres_in_view(self, route: tuple[str, ...]) -> float:
        """How much of the route's edges some camera sees (m; junctions not counted)."""
        return sum(self._views[e][2] for e in route)

    def through(
        self, edges: tuple[str, ...], rng: np.random.Generator
    ) -> tuple[tuple[str, ...], float]:
        """``edges`` run on backwards and forwards, an edge at a time drawn at random (one
        that starts, or ends, out of view where there is one; no U-turns), until the route
        starts and ends out of every camera's view or at the network's edge: on a real road
        no vehicle appears or vanishes in view. Returns the route and the distance (m) along
        it to the start of ``edges``."""
        route = list(edges)
        for _ in range(LEAD_EDGES):
            if self._views[route[0]][0]:
                break
            head = self.net.edges[route[0]]
            back = [
                e
                for e in self._predecessors.get(route[0], [])
                if e not in route and self.net.edges[e].from_node != head.to_node
            ]
            if not back:
                break
            back = [e for e in back if self._views[e][0]] or back  # the shortest way
            route.insert(0, back[int(rng.integers(len(back)))])
        for _ in range(LEAD_EDGES):
            if self._views[route[-1]][1]:
                break
            tail = self.net.edges[route[-1]]
            on = [
                e
                for e in self.net.successors(route[-1])
                if e not in route and self.net.edges[e].to_node != tail.from_node
            ]
            if not on:
                break
            on = [e for e in on if self._views[e][1]] or on
            route.append(on[int(rng.integers(len(on)))])
        k = route.index(edges[0])
        return tuple(route), self.distance_to(route, k)

    def distance_to(self, route: list[str] | tuple[str, ...], k: int) -> float:
        """Distance (m) along ``route`` from its start to the start of its ``k``-th edge."""
        if k == 0:
            return 0.0

        def length(edges: list[str]) -> float:
            pts = self.net.route_shape(edges)
            return float(np.hypot(*np.diff(pts, axis=0).T).sum())

        return length(list(route[: k + 1])) - length([route[k]])

    def _links(self, m: Manoeuvre) -> dict[str, Connection]:
        """The manoeuvre's connection at each junction it passes (by junction id)."""
        out = {}
        for e, nxt in zip(m.edges[:-1], m.edges[1:], strict=True):
            c = self.net.connection(e, nxt)
            if c is not None:
                out[self.net.edges[e].to_node] = c
        return out

    def _pair(
        self, zid: str, ma: Manoeuvre, mb: Manoeuvre, hit: tuple[float, float]
    ) -> ConflictPair:
        la, lb = self._links(ma), self._links(mb)
        shared = [n for n in la if n in lb]
        node = ""
        if shared:
            path = self.paths[ma.id]
            i = min(int(np.searchsorted(path.arc, hit[0])), len(path.points) - 1)
            at = path.points[i]
            node = min(shared, key=lambda n: math.dist(self.net.junctions[n].xy, at))
        return ConflictPair(
            zid,
            ma.id,
            mb.id,
            *hit,
            merging=ma.edges[-1] == mb.edges[-1],
            node=node,
            link_a=la.get(node),
            link_b=lb.get(node),
        )

    def kinds(self) -> tuple[str, ...]:
        """The kinds of :data:`KINDS` this world can stage."""
        return tuple(k for k in KINDS if k in ("rear-end", "scripted") or self.candidates(k))

    def candidates(self, kind: str) -> list[tuple[ConflictPair, str]]:
        """Conflict pairs that can stage ``kind`` (red-light, failure-to-yield, merge), each
        with the side (``"a"`` or ``"b"``) that offends."""
        out = []
        for c in self.conflicts:
            if (kind == "merge") != c.merging:
                continue
            for side in ("a", "b"):
                if self._offends(c, side, kind, None):
                    out.append((c, side))
        return out

    def _offends(self, c: ConflictPair, side: str, kind: str, t: float | None) -> bool:
        """Whether the ``side`` driver of ``c`` offends as ``kind`` at simulation time ``t``
        (None: in some phase of the signal's cycle)."""
        mine, other = (c.link_a, c.link_b) if side == "a" else (c.link_b, c.link_a)
        if mine is None or other is None:
            return False
        program = self.net.signals.get(mine.tl or "")
        signalled = (
            program is not None
            and mine.tl == other.tl
            and mine.link_index is not None
            and other.link_index is not None
        )
        if kind == "red-light" and not signalled:
            return False
        if not signalled:
            yields = c.yields()
            return yields == side or (kind == "merge" and yields is None)
        assert program is not None and mine.link_index is not None
        assert other.link_index is not None
        states = [s for _, s in program.phases] if t is None else [program.state_at(t)]
        m, o = mine.link_index, other.link_index
        if kind == "red-light":
            return any(st[m] == "r" and st[o] in "Gg" for st in states)
        if kind == "failure-to-yield":
            return any(st[m] == "g" and st[o] == "G" for st in states)
        return any(st[m] in "Gg" and st[o] in "Gg" for st in states)  # merge

    def offence_windows(
        self, c: ConflictPair, side: str, kind: str, t0: float, t1: float, margin: float = 1.0
    ) -> list[tuple[float, float]]:
        """Scenario-time intervals within ``[t0, t1]`` where the offence holds from ``margin``
        seconds before to ``margin`` after (signals), sampled every 0.25 s."""
        times = np.arange(t0 - margin, t1 + margin + 1e-9, 0.25)
        ok = np.array([self._offends(c, side, kind, float(t) + PREROLL_S) for t in times])
        k = int(round(margin / 0.25))
        good = [float(times[i]) for i in range(k, len(times) - k) if ok[i - k : i + k + 1].all()]
        if not good:
            return []
        out, start, prev = [], good[0], good[0]
        for t in good[1:]:
            if t - prev > 0.26:
                out.append((start, prev))
                start = t
            prev = t
        out.append((start, prev))
        return out


@dataclass(frozen=True)
class ScenarioPlan:
    """What a scenario was asked to contain: its conflict, of which ``kind``, who offends
    (``offender``; the other of s0/s1 is the ordinary driver) and when they should meet."""

    id: str
    label: str
    seed: int
    specs: tuple[VehicleSpec, ...]
    conflict: ConflictPair
    meet_t: float
    kind: str = "scripted"
    offender: str = "s0"
    drivers: str = "perfect"


def _colour(rng: np.random.Generator) -> tuple[int, int, int]:
    return (int(rng.integers(20, 235)), int(rng.integers(20, 235)), int(rng.integers(20, 235)))


def _vtype(rng: np.random.Generator, allow_bus: bool = True) -> str:
    types = [t for t in VEHICLE_TYPES if allow_bus or t.id != "bus"]
    p = np.array([t.share for t in types])
    return types[int(rng.choice(len(types), p=p / p.sum()))].id


def draw_driver(rng: np.random.Generator) -> DriverProfile:
    """An ordinary driver: imperfection 0.2-0.7, headway 0.8-1.6 s, deciding every 0.05-0.5 s,
    wanting 0.8-1.25 of the limit, and one in seven impatient (accepts shorter gaps)."""
    return DriverProfile(
        sigma=float(rng.uniform(0.2, 0.7)),
        tau=float(rng.uniform(0.8, 1.6)),
        action_step_s=float(rng.choice([0.0, 0.1, 0.2, 0.5], p=[0.4, 0.3, 0.2, 0.1])),
        speed_factor=float(np.clip(rng.normal(1.0, 0.1), 0.8, 1.25)),
        impatience=float(rng.uniform(0.5, 1.0)) if rng.random() < 1 / 7 else 0.0,
    )


def _background(
    d: _Draw,
    keep_clear: set[tuple[str, float]],
    tight_followers: bool,
    approaches: set[tuple[str, float]] | None = None,
) -> list[VehicleSpec]:
    """Background traffic on random manoeuvres (60% continuing into the next), each run on
    from and to a point out of every camera's view (:meth:`TwinWorld.through`) and kept with
    the probability that leaves each draw as many metres driven in view as its manoeuvres
    alone would have; none
    passing an edge of ``keep_clear`` (edge, the time a conflict driver starts it) within
    6 s of that driver, nor driving a conflict driver's ``approaches`` (edge, its time
    there) from 30 s before to 6 s after it (a queue there would stop the offender before
    it offends); each driver's profile from ``d.driver()``."""
    world, rng, duration = d.world, d.rng, d.duration
    ms = world.layout.manoeuvres
    successors: dict[str, list[Manoeuvre]] = {}
    for m in ms:
        successors.setdefault(m.edges[0], []).append(m)
    n_bg = int(rng.poisson(2.0 * len(world.layout.zones) * (duration + BACKGROUND_S) / 15.0))
    k = 0
    specs = []
    for _ in range(n_bg):
        m = ms[int(rng.integers(len(ms)))]
        edges = list(m.edges)
        nxt = successors.get(edges[-1], [])
        if nxt and rng.random() < 0.6:
            edges += list(nxt[int(rng.integers(len(nxt)))].edges[1:])
        at = float(rng.uniform(-BACKGROUND_S, duration - 2.0))  # when it starts the manoeuvre
        route, lead = world.through(tuple(edges), rng)
        if rng.random() * world.metres_in_view(route) > world.metres_in_view(tuple(edges)):
            continue  # the run-on is seen too: as much traffic in view as before
        speed = min(world.net.edges[e].lanes[0].speed for e in route[: route.index(edges[0]) + 1])
        depart = max(at - lead / speed, -PREROLL_S)
        times = _edge_times(world, route, depart, speed)
        if any(abs(times.get(e, math.inf) - t) < 6.0 for e, t in keep_clear):
            continue  # keep the conflict drivers' lanes clear
        if any(t - 30.0 < times.get(e, math.inf) < t + 6.0 for e, t in approaches or ()):
            continue
        platoon = 2 if tight_followers and rng.random() < 0.3 else 1
        for p in range(platoon):  # a tight follower, 1.1-1.6 s behind
            k += 1
            specs.append(
                VehicleSpec(
                    f"b{k}",
                    route,
                    depart + p * float(rng.uniform(1.1, 1.6)),
                    _vtype(rng),
                    None,
                    m.id,
                    _colour(rng),
                    driver=d.driver(),
                )
            )
    return specs


def _on_schedule(plan: ScenarioPlan, sim: SimResult) -> bool:
    """Whether every conflict driver came off its lead-in with a lag (or lead) it can make up
    by its phase's ``due_s`` at no more than ``CATCH_UP`` of its speed."""
    for sp in plan.specs:
        if sp.vid not in sim.lags or len(sp.phases) < 2:
            continue
        lead, nxt = sp.phases[0], sp.phases[1]
        window = max((nxt.due_s if nxt.due_s is not None else lead.until_s) - lead.until_s, 0.5)
        speed = nxt.speed if nxt.speed else (lead.speed or 1.0)
        if abs(sim.lags[sp.vid]) / window > CATCH_UP * speed:
            return False
    return True


def _edge_times(
    world: TwinWorld, route: tuple[str, ...], depart: float, speed: float
) -> dict[str, float]:
    """When a vehicle departing at ``depart`` and holding ``speed`` starts each edge."""
    return {e: depart + world.distance_to(route, k) / speed for k, e in enumerate(route)}


def _lead_in(
    world: TwinWorld, route: tuple[str, ...], edges: tuple[str, ...], dep: float, speed: float
) -> tuple[float, set[tuple[str, float]], tuple[Phase, ...]]:
    """For a conflict driver due at the start of its manoeuvre ``edges`` at ``dep``, holding
    ``speed``, on ``route`` (its run-on): its departure, the edges to keep clear with its time
    at each, and the careful phase that drives the run-on before its script starts."""
    k = route.index(edges[0])
    depart = dep - world.distance_to(route, k) / speed
    times = _edge_times(world, route, depart, speed)
    lead = (Phase(dep, speed, lead_in=True),) if k else ()
    return depart, {(e, times[e]) for e in route[: k + 1]}, lead


def plan_scenario(
    world: TwinWorld,
    sid: str,
    label: str,
    seed: int,
    duration: float,
    kind: str = "scripted",
    drivers: str = "perfect",
) -> ScenarioPlan:
    """Draw a scenario of ``kind``: the conflict, its timing, and background traffic."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if drivers not in DRIVERS:
        raise ValueError(f"drivers must be one of {', '.join(DRIVERS)}, got {drivers!r}")
    rng = np.random.default_rng(seed)
    # Driver profiles from a stream of their own: the scripted kind's draws stay as they were.
    profiles = np.random.default_rng([seed, 1]) if drivers == "varied" else None
    draw = _Draw(world, sid, label, seed, duration, rng, profiles)
    if kind == "scripted":
        return _plan_scripted(draw)
    if kind == "rear-end":
        return _plan_rear_end(draw)
    return _plan_crossing(draw, kind)


@dataclass(frozen=True)
class _Draw:
    """What every kind's planner draws a scenario from."""

    world: TwinWorld
    sid: str
    label: str
    seed: int
    duration: float
    rng: np.random.Generator
    profiles: np.random.Generator | None  # None: SUMO's own drivers

    @property
    def drivers(self) -> str:
        return "perfect" if self.profiles is None else "varied"

    def driver(self) -> DriverProfile | None:
        """The next ordinary driver's profile (None: SUMO's own)."""
        return None if self.profiles is None else draw_driver(self.profiles)


def _plan_scripted(d: _Draw) -> ScenarioPlan:
    world, sid, label, seed, duration = d.world, d.sid, d.label, d.seed, d.duration
    rng = d.rng
    conflict = world.conflicts[int(rng.integers(len(world.conflicts)))]
    meet = float(rng.uniform(0.45, 0.75) * duration)
    va, vb = float(rng.uniform(7.0, 12.0)), float(rng.uniform(7.0, 12.0))
    ta, tb = _vtype(rng, allow_bus=False), _vtype(rng, allow_bus=False)
    gap = 0.0 if label == "collision" else float(rng.uniform(1.2, 2.5)) * rng.choice([-1, 1])
    la, lb = TYPE_BY_ID[ta].length, TYPE_BY_ID[tb].length
    man = {m.id: m for m in world.layout.manoeuvres}
    # The front bumper starts at the vehicle's length (SUMO's departPos "base").
    dep_a = meet - (conflict.s_a - la) / va
    dep_b = meet + gap - (conflict.s_b - lb) / vb
    specs, clear = [], set()
    for vid, mid, dep, vtype, v in (
        ("s0", conflict.a, dep_a, ta, va),
        ("s1", conflict.b, dep_b, tb, vb),
    ):
        edges = man[mid].edges
        route = world.through(edges, rng)[0]
        depart, keep, lead = _lead_in(world, route, edges, dep, v)
        clear |= keep
        # Checks off and the lane held once the manoeuvre starts (careful before it).
        due = meet if vid == "s0" else meet + gap  # when it reaches the conflict point
        script = (*lead, Phase(math.inf, v, 0, lane_changes=False, due_s=due))
        specs.append(VehicleSpec(vid, route, depart, vtype, None, mid, _colour(rng), phases=script))
    specs += _background(d, clear, label == "safe")
    return ScenarioPlan(sid, label, seed, tuple(specs), conflict, meet, drivers=d.drivers)


def _plan_rear_end(d: _Draw) -> ScenarioPlan:
    """A leader (s1) brakes hard to a stop 6-14 m before a zone's centre; its follower (s0)
    keeps its speed, its gap keeping off, for a reaction time after the leader starts braking:
    1.2-2.5 s (a collision) or 0.3-1.0 s (late, hard braking: the near miss)."""
    world, sid, label, seed, duration = d.world, d.sid, d.label, d.seed, d.duration
    rng = d.rng
    ms = world.layout.manoeuvres
    for _ in range(50):
        m = ms[int(rng.integers(len(ms)))]
        path = world.paths[m.id]
        zone = world.zone(m.zone)
        near = int(np.argmin(np.hypot(*(path.points - np.asarray(zone.center)).T)))
        v = float(rng.uniform(8.0, 12.0))
        decel = float(rng.uniform(4.0, 6.0))
        s_stop = float(path.arc[near]) - float(rng.uniform(6.0, 14.0))
        s_brake = s_stop - v * v / (2 * decel)
        tl, tf = _vtype(rng, allow_bus=False), _vtype(rng, allow_bus=False)
        if s_brake > TYPE_BY_ID[tl].length + 25.0:
            break
    else:
        raise ValueError(f"{world.net.file}: no manoeuvre long enough for a rear-end")
    t_brake = float(rng.uniform(0.45, 0.7) * duration)
    headway = float(rng.uniform(1.2, 2.2))
    reaction = float(rng.uniform(1.2, 2.5) if label == "collision" else rng.uniform(0.3, 1.0))
    stand = float(rng.uniform(2.0, 4.0))
    dep_l = t_brake - (s_brake - TYPE_BY_ID[tl].length) / v
    dep_f = dep_l + headway
    route = world.through(m.edges, rng)[0]
    depart_l, clear_l, lead_l = _lead_in(world, route, m.edges, dep_l, v)
    depart_f, clear_f, lead_f = _lead_in(world, route, m.edges, dep_f, v)
    leader = VehicleSpec(
        "s1",
        route,
        depart_l,
        tl,
        route_id=m.id,
        color=_colour(rng),
        phases=(
            *lead_l,
            Phase(t_brake, v, due_s=t_brake),
            Phase(t_brake + v / decel + stand, 0.0, decel=decel),
        ),
    )
    follower = VehicleSpec(
        "s0",
        route,
        depart_f,
        tf,
        route_id=m.id,
        color=_colour(rng),
        driver=d.driver(),
        phases=(
            *lead_f,
            Phase(t_brake + reaction, v, CAREFUL & ~SAFE_SPEED, due_s=t_brake + reaction),
        ),
    )
    clear = clear_l | clear_f
    specs = [follower, leader, *_background(d, clear, False)]
    # The pair as a conflict of the route with itself, met where the leader stops.
    pair = ConflictPair(m.zone, m.id, m.id, s_stop, s_stop)
    return ScenarioPlan(sid, label, seed, tuple(specs), pair, t_brake, "rear-end", "s0", d.drivers)


# What each kind's offender stops regarding (SUMO speed-mode bits off).
OFFENCE = {
    "red-light": (CAREFUL & ~RED_LIGHT & ~RIGHT_OF_WAY) | IGNORE_FOES_INSIDE,
    "failure-to-yield": (CAREFUL & ~RIGHT_OF_WAY) | IGNORE_FOES_INSIDE,
    "merge": (CAREFUL & ~RIGHT_OF_WAY & ~SAFE_SPEED) | IGNORE_FOES_INSIDE,
}


def _plan_crossing(d: _Draw, kind: str) -> ScenarioPlan:
    """The offender (s0) on the link that must stop or yield holds its speed through the
    conflict; the other (s1) has the right of way, holds its speed until ``REACT_S`` before
    the meeting and then drives as SUMO's drivers do. A near miss: the offender is 1-2 s
    ahead of the other at the conflict point."""
    world, sid, label, seed, duration = d.world, d.sid, d.label, d.seed, d.duration
    rng = d.rng
    cands = world.candidates(kind)
    if not cands:
        raise ValueError(f"{world.net.file}: no {kind} conflict in the camera zones")
    for _ in range(50):
        c, side = cands[int(rng.integers(len(cands)))]
        windows = world.offence_windows(c, side, kind, 0.45 * duration, 0.75 * duration)
        if windows:
            break
    else:
        raise ValueError(f"{world.net.file}: no time in the scenario for a {kind} conflict")
    lengths = np.array([b - a + 0.25 for a, b in windows])
    w0, w1 = windows[int(rng.choice(len(windows), p=lengths / lengths.sum()))]
    meet = float(rng.uniform(w0, w1))
    v_o, v_v = float(rng.uniform(7.0, 12.0)), float(rng.uniform(7.0, 12.0))
    t_o, t_v = _vtype(rng, allow_bus=False), _vtype(rng, allow_bus=False)
    gap = 0.0 if label == "collision" else float(rng.uniform(1.0, 2.0))
    man = {m.id: m for m in world.layout.manoeuvres}
    m_o, s_o = (man[c.a], c.s_a) if side == "a" else (man[c.b], c.s_b)
    m_v, s_v = (man[c.b], c.s_b) if side == "a" else (man[c.a], c.s_a)
    dep_o = meet - (s_o - TYPE_BY_ID[t_o].length) / v_o
    dep_v = meet + gap - (s_v - TYPE_BY_ID[t_v].length) / v_v
    route_o = world.through(m_o.edges, rng)[0]
    route_v = world.through(m_v.edges, rng)[0]
    depart_o, clear_o, lead_o = _lead_in(world, route_o, m_o.edges, dep_o, v_o)
    depart_v, clear_v, lead_v = _lead_in(world, route_v, m_v.edges, dep_v, v_v)
    offender = VehicleSpec(
        "s0",
        route_o,
        depart_o,
        t_o,
        route_id=m_o.id,
        color=_colour(rng),
        phases=(*lead_o, Phase(meet + 3.0, v_o, OFFENCE[kind], due_s=meet)),
    )
    other = VehicleSpec(
        "s1",
        route_v,
        depart_v,
        t_v,
        route_id=m_v.id,
        color=_colour(rng),
        driver=d.driver(),
        phases=(*lead_v, Phase(meet + gap - REACT_S, v_v, due_s=meet + gap - REACT_S)),
    )
    clear = clear_o | clear_v
    links = (
        (c.link_a, dep_o if side == "a" else dep_v),
        (c.link_b, dep_v if side == "a" else dep_o),
    )
    approaches = {(link.from_edge, dep) for link, dep in links if link is not None}
    specs = [
        offender,
        other,
        *_background(d, clear, False, approaches),
    ]
    # The conflict as offender (a) and the other (b).
    pair = ConflictPair(
        c.zone,
        m_o.id,
        m_v.id,
        s_o,
        s_v,
        c.merging,
        c.node,
        c.link_a if side == "a" else c.link_b,
        c.link_b if side == "a" else c.link_a,
    )
    return ScenarioPlan(sid, label, seed, tuple(specs), pair, meet, kind, "s0", d.drivers)


def _collisions(sim: SimResult, infos: dict[str, VehicleInfo]) -> list[CollisionEvent]:
    """Footprint overlaps, first contact per pair; SUMO reports mark which SUMO also saw."""
    reported = {tuple(sorted((a, b))) for _, a, b in sim.collisions}
    first: dict[tuple[str, str], CollisionEvent] = {}
    for t, st in zip(sim.times, sim.states, strict=True):
        if len(st) < 2:
            continue
        vids = [sim.vids[int(i)] for i in st[:, 0]]
        diag = np.array([math.hypot(infos[v].length, infos[v].width) for v in vids])
        d = np.hypot(st[:, None, 1] - st[None, :, 1], st[:, None, 2] - st[None, :, 2])
        ii, jj = np.nonzero(np.triu(d <= (diag[:, None] + diag[None, :]) / 2, k=1))
        for i, j in zip(ii, jj, strict=True):
            pair = (vids[i], vids[j]) if vids[i] < vids[j] else (vids[j], vids[i])
            if pair in first:
                continue
            fa = footprint(
                st[i, 1], st[i, 2], st[i, 3], infos[vids[i]].length, infos[vids[i]].width
            )
            fb = footprint(
                st[j, 1], st[j, 2], st[j, 3], infos[vids[j]].length, infos[vids[j]].width
            )
            if footprints_overlap(fa, fb):
                first[pair] = CollisionEvent(
                    float(t), pair, overlap_point(fa, fb), pair in reported
                )
    return sorted(first.values(), key=lambda c: (c.t, c.ids))


def _seen(cameras: list[PinholeCamera], xy: tuple[float, float], margin: float = 0.1) -> bool:
    """Inside some camera's view, at least ``margin`` of the image away from its border."""
    for cam in cameras:
        uv, front = cam.project(np.array([[xy[0], xy[1], 0.0]]))
        mx, my = margin * cam.width, margin * cam.height
        if front[0] and mx <= uv[0, 0] < cam.width - mx and my <= uv[0, 1] < cam.height - my:
            return True
    return False


def _track(truth: ScenarioTruth, vid: str) -> tuple[FloatArray, FloatArray]:
    """A vehicle's frame times ``(K,)`` and poses ``(K, 4)``: x, y, heading, speed."""
    idx = next((k for k, v in enumerate(truth.vehicles) if v.vid == vid), None)
    if idx is None:
        return np.zeros(0), np.zeros((0, 4))
    sel = truth.pose_vehicle == idx
    return truth.frame_times[truth.pose_frame[sel]], truth.pose[sel]


def _signal(truth: ScenarioTruth, link: Connection | None, t: float) -> str | None:
    """The signal letter of ``link`` at scenario time ``t`` (None: not signalised)."""
    if link is None or link.tl is None or link.link_index is None:
        return None
    states = truth.signals.get(link.tl)
    if not states:
        return None
    return states[truth.frame_at(t)][link.link_index]


def _right_of_way(pair: ConflictPair, sig_a: str | None, sig_b: str | None) -> str | None:
    """``"a"``, ``"b"`` or None: whose way it was, by the signals where they differ in rank
    (protected green over green that yields over yellow over red), else by priority."""
    rank = {"G": 3, "g": 2, "y": 1, "Y": 1, "r": 0, "u": 0}
    if sig_a is not None and sig_b is not None and rank.get(sig_a) != rank.get(sig_b):
        return "a" if rank.get(sig_a, 0) > rank.get(sig_b, 0) else "b"
    yields = pair.yields()
    return None if yields is None else ("b" if yields == "a" else "a")


def _pet(
    ta: FloatArray,
    pa: FloatArray,
    la: float,
    tb: FloatArray,
    pb: FloatArray,
    lb: float,
    at: FloatArray,
    radius: float = 1.5,
) -> float | None:
    """Post-encroachment time at the conflict point ``at``: from the first vehicle leaving a
    circle of ``radius`` round it (its centre within half its length plus ``radius``) to the
    second entering it; 0 when both are in it at once, None if either never is."""

    def inside(t: FloatArray, p: FloatArray, length: float) -> tuple[float, float] | None:
        near = np.hypot(p[:, 0] - at[0], p[:, 1] - at[1]) <= length / 2 + radius
        return (float(t[near][0]), float(t[near][-1])) if near.any() else None

    a, b = inside(ta, pa, la), inside(tb, pb, lb)
    if a is None or b is None:
        return None
    first, second = (a, b) if a[0] <= b[0] else (b, a)
    return max(0.0, second[0] - first[1])


def _max_decel(t: FloatArray, p: FloatArray, until: float | None = None) -> float:
    """The hardest braking, m/s^2 (speed change over 0.25 s windows), up to time ``until``."""
    if until is not None:
        keep = t <= until
        t, p = t[keep], p[keep]
    if len(t) < 3:
        return 0.0
    k = max(1, int(round(0.25 / max(float(np.median(np.diff(t))), 1e-3))))
    if len(t) <= k:
        return 0.0
    dv = (p[k:, 3] - p[:-k, 3]) / (t[k:] - t[:-k])
    return float(max(0.0, -dv.min()))


def describe_conflict(world: TwinWorld, plan: ScenarioPlan, truth: ScenarioTruth) -> dict[str, Any]:
    """What the conflict of s0 and s1 turned out to be: its kind, the offender, whose way it
    was, the signals at the meeting, and how close it came: the true post-encroachment time
    (crossing and merging kinds), the smallest time to collision, the offender's hardest
    braking before contact."""
    c = plan.conflict
    contact = next((e.t for e in truth.collisions if set(e.ids) == {"s0", "s1"}), None)
    at_t = contact if contact is not None else plan.meet_t
    sig_a, sig_b = _signal(truth, c.link_a, at_t), _signal(truth, c.link_b, at_t)
    ta, pa = _track(truth, "s0")
    tb, pb = _track(truth, "s1")
    info = {v.vid: v for v in truth.vehicles}
    out: dict[str, Any] = {"kind": plan.kind, "offender": plan.offender, "drivers": plan.drivers}
    if plan.kind == "rear-end":
        out["right_of_way"] = "s1"  # the leader: the follower must keep its distance
    else:
        row = _right_of_way(c, sig_a, sig_b)
        out["right_of_way"] = None if row is None else ("s0" if row == "a" else "s1")
    if sig_a is not None or sig_b is not None:
        out["signals"] = {"s0": sig_a, "s1": sig_b}
    pet = None
    if plan.kind != "rear-end" and len(pa) and len(pb):
        path = world.paths[c.a]
        point = path.points[min(int(np.searchsorted(path.arc, c.s_a)), len(path.points) - 1)]
        la = info["s0"].length if "s0" in info else 4.5
        lb = info["s1"].length if "s1" in info else 4.5
        pet = _pet(ta, pa[:, :2], la, tb, pb[:, :2], lb, point)
    out["pet_s"] = None if pet is None else round(pet, 3)
    radius = contact_radius(info["s0"], info["s1"]) if "s0" in info and "s1" in info else 0.0
    ttc = None
    if contact is not None:
        ttc = 0.0
    elif radius:
        ttc = min_time_to_collision(ta, pa, tb, pb, radius)
    out["min_ttc_s"] = None if ttc is None else round(ttc, 3)
    out["offender_max_decel"] = round(_max_decel(ta, pa, contact), 3)
    return out


def _as_planned(world: TwinWorld, plan: ScenarioPlan, truth: ScenarioTruth) -> bool:
    """Whether a new-kind scenario is the conflict it was planned as (beyond its label)."""
    if plan.kind == "scripted":
        return True
    d = describe_conflict(world, plan, truth)
    if plan.kind == "red-light" and (d.get("signals") or {}).get("s0") != "r":
        return False
    if plan.label == "collision":
        return True
    if plan.kind == "rear-end":
        return bool(d["offender_max_decel"] >= HARD_BRAKING)
    return d["pet_s"] is not None and d["pet_s"] <= 2.5


def simulate_scenario(
    world: TwinWorld,
    sid: str,
    label: str,
    seed: int,
    duration: float,
    fps: float,
    max_tries: int = 12,
    kind: str = "scripted",
    drivers: str = "perfect",
) -> tuple[ScenarioPlan, ScenarioTruth]:
    """Plan, simulate and check a scenario; redraw with seed+1000*k until it is what it says
    (see the module's docstring; the new kinds get four times the draws)."""
    cams = [c.model for c in world.layout.cameras]
    tries = max_tries if kind == "scripted" else 4 * max_tries
    for attempt in range(tries):
        s = seed + 1000 * attempt
        plan = plan_scenario(world, sid, label, s, duration, kind, drivers)
        sim = run_sumo(world.net, plan.specs, duration, fps, seed=s, preroll=PREROLL_S)
        spec_of = {sp.vid: sp for sp in plan.specs}
        infos = {}
        for vid in sim.vids:
            sp = spec_of[vid]
            vt = TYPE_BY_ID[sp.vtype]
            infos[vid] = VehicleInfo(
                vid,
                vt.id,
                vt.cls,
                vt.length,
                vt.width,
                vt.height,
                sp.edges,
                sp.color,
                sp.speed is not None or bool(sp.phases),
            )
        if not _on_schedule(plan, sim):
            continue  # held up on its lead-in (a red light, a queue): not the planned conflict
        events = _collisions(sim, infos)
        # In the recording (a collision in its first frame happened before it).
        seen = [e for e in events if _seen(cams, e.at) and e.t > 0.0]
        ok = (label == "collision" and any(set(e.ids) == {"s0", "s1"} for e in seen)) or (
            label == "safe" and not events
        )
        if ok:
            truth = _truth(sim, infos, events, fps)
            if _as_planned(world, plan, truth):
                return plan, truth
    raise RuntimeError(
        f"scenario {sid}: no {kind} {label} outcome in {tries} draws from seed {seed}"
    )


def _truth(
    sim: SimResult, infos: dict[str, VehicleInfo], events: list[CollisionEvent], fps: float
) -> ScenarioTruth:
    order = {v: k for k, v in enumerate(sim.vids)}
    frames, veh, pose = [], [], []
    for k, st in enumerate(sim.states):
        for row in st:
            frames.append(k)
            veh.append(order[sim.vids[int(row[0])]])
            pose.append(row[1:5])
    return ScenarioTruth(
        fps=fps,
        frame_times=np.round(sim.times, 9),
        vehicles=[infos[v] for v in sim.vids],
        pose_frame=np.asarray(frames, dtype=np.int32),
        pose_vehicle=np.asarray(veh, dtype=np.int32),
        pose=np.asarray(pose, dtype=np.float64).reshape(-1, 4),
        collisions=events,
        signals=sim.signals,
    )
