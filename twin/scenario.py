"""Scenarios: background traffic plus one scripted conflict, simulated, checked and recorded.

A *collision* scenario times its conflict pair to meet; a *safe* scenario times it to pass
the conflict point 1.2-2.5 s apart (a near miss), and adds tight following. Every collision is
confirmed by a footprint-overlap test (SUMO misses some follow-on crashes and reports others
several times), deduplicated by pair; a collision scenario must hold a confirmed collision seen
by a camera, a safe one must hold none, else the scenario is drawn again with the next seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vtwin.common.geometry import PinholeCamera
from vtwin.common.paths import RoutePath
from vtwin.twin.layout import Manoeuvre, TwinLayout, Zone
from vtwin.twin.network import Network
from vtwin.twin.traffic import (
    TYPE_BY_ID,
    VEHICLE_TYPES,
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
    footprint,
    footprints_overlap,
    overlap_point,
)

__all__ = ["ConflictPair", "ScenarioPlan", "TwinWorld", "simulate_scenario"]

PREROLL_S = 20.0


@dataclass(frozen=True)
class ConflictPair:
    """Two manoeuvres of one zone whose centre lines cross or merge, and where (arc lengths)."""

    zone: str
    a: str
    b: str
    s_a: float
    s_b: float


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
                        world.conflicts.append(ConflictPair(zid, ma.id, mb.id, *hit))
        if not world.conflicts:
            raise ValueError(f"{net.file}: no crossing or merging manoeuvres in any zone")
        return world

    def zone(self, zid: str) -> Zone:
        return next(z for z in self.layout.zones if z.id == zid)


@dataclass(frozen=True)
class ScenarioPlan:
    """What a scenario was asked to contain."""

    id: str
    label: str
    seed: int
    specs: tuple[VehicleSpec, ...]
    conflict: ConflictPair
    meet_t: float


def _colour(rng: np.random.Generator) -> tuple[int, int, int]:
    return (int(rng.integers(20, 235)), int(rng.integers(20, 235)), int(rng.integers(20, 235)))


def _vtype(rng: np.random.Generator, allow_bus: bool = True) -> str:
    types = [t for t in VEHICLE_TYPES if allow_bus or t.id != "bus"]
    p = np.array([t.share for t in types])
    return types[int(rng.choice(len(types), p=p / p.sum()))].id


def plan_scenario(
    world: TwinWorld, sid: str, label: str, seed: int, duration: float
) -> ScenarioPlan:
    """Draw a scenario: the conflict pair, its timing, and background traffic."""
    rng = np.random.default_rng(seed)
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
    specs = [
        VehicleSpec("s0", man[conflict.a].edges, dep_a, ta, va, conflict.a, _colour(rng)),
        VehicleSpec("s1", man[conflict.b].edges, dep_b, tb, vb, conflict.b, _colour(rng)),
    ]
    scripted_entries = {(man[conflict.a].edges[0], dep_a), (man[conflict.b].edges[0], dep_b)}
    ms = world.layout.manoeuvres
    successors: dict[str, list[Manoeuvre]] = {}
    for m in ms:
        successors.setdefault(m.edges[0], []).append(m)
    n_bg = int(rng.poisson(2.0 * len(world.layout.zones) * (duration + PREROLL_S) / 15.0))
    k = 0
    for _ in range(n_bg):
        m = ms[int(rng.integers(len(ms)))]
        edges = list(m.edges)
        nxt = successors.get(edges[-1], [])
        if nxt and rng.random() < 0.6:
            edges += list(nxt[int(rng.integers(len(nxt)))].edges[1:])
        depart = float(rng.uniform(-PREROLL_S, duration - 2.0))
        if any(edges[0] == e and abs(depart - d) < 6.0 for e, d in scripted_entries):
            continue  # keep the scripted drivers' lanes clear: they brake for nobody
        platoon = 2 if label == "safe" and rng.random() < 0.3 else 1
        for p in range(platoon):  # a tight follower, 1.1-1.6 s behind
            k += 1
            specs.append(
                VehicleSpec(
                    f"b{k}",
                    tuple(edges),
                    depart + p * float(rng.uniform(1.1, 1.6)),
                    _vtype(rng),
                    None,
                    m.id,
                    _colour(rng),
                )
            )
    return ScenarioPlan(sid, label, seed, tuple(specs), conflict, meet)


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


def simulate_scenario(
    world: TwinWorld,
    sid: str,
    label: str,
    seed: int,
    duration: float,
    fps: float,
    max_tries: int = 12,
) -> tuple[ScenarioPlan, ScenarioTruth]:
    """Plan, simulate and check a scenario; redraw with seed+1000*k until it is what it says."""
    cams = [c.model for c in world.layout.cameras]
    for attempt in range(max_tries):
        s = seed + 1000 * attempt
        plan = plan_scenario(world, sid, label, s, duration)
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
                sp.speed is not None,
            )
        events = _collisions(sim, infos)
        seen = [e for e in events if _seen(cams, e.at)]
        ok = (label == "collision" and any(set(e.ids) == {"s0", "s1"} for e in seen)) or (
            label == "safe" and not events
        )
        if ok:
            return plan, _truth(sim, infos, events, fps)
    raise RuntimeError(f"scenario {sid}: no {label} outcome in {max_tries} draws from seed {seed}")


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
    )
