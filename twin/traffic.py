"""Traffic in the twin: SUMO (through libsumo) moves every vehicle; we script who drives where.

A scenario is background traffic on random routes plus one conflict (see
:mod:`vtwin.twin.scenario`). Background drivers obey the rules but need not be perfect: a
:class:`DriverProfile` gives each its own imperfection (``sigma``), reaction time (``tau``,
action step), speed factor and impatience. A conflict's drivers follow timed
:class:`Phase` s: hold a speed (SUMO's safety checks still apply unless the phase's speed mode
turns them off), brake to a stop, or drive as SUMO would; an offender's phase turns off just
the check it fails (right of way, red light, the gap to its leader), so the other driver reacts
as a real one. The legacy scripted pair (``VehicleSpec.speed``) holds a constant speed with
every check off (speed mode 0). SUMO reports the collisions (``--collision.check-junctions``);
the signal states of every traffic light are recorded per frame.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vtwin.common.paths import RoutePath
from vtwin.twin.layout import Manoeuvre
from vtwin.twin.network import Network

__all__ = [
    "CATCH_UP",
    "CAREFUL",
    "IGNORE_FOES_INSIDE",
    "MAX_ACCEL",
    "MAX_DECEL",
    "RED_LIGHT",
    "RIGHT_OF_WAY",
    "SAFE_SPEED",
    "VEHICLE_TYPES",
    "DriverProfile",
    "Phase",
    "SimResult",
    "VehicleSpec",
    "VehicleType",
    "conflict_points",
    "run_sumo",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class VehicleType:
    """Body size in metres and detector class index."""

    id: str
    cls: int
    length: float
    width: float
    height: float
    share: float


VEHICLE_TYPES = (
    VehicleType("car", 0, 4.5, 1.8, 1.5, 0.7),
    VehicleType("van", 1, 5.6, 2.0, 2.3, 0.2),
    VehicleType("bus", 2, 11.0, 2.5, 3.1, 0.1),
)
TYPE_BY_ID = {t.id: t for t in VEHICLE_TYPES}


# SUMO speed-mode bits: what a driver regards (all five: 31, SUMO's default); the sixth,
# when set, makes it disregard foes already inside the junction too.
SAFE_SPEED, MAX_ACCEL, MAX_DECEL, RIGHT_OF_WAY, RED_LIGHT = 1, 2, 4, 8, 16
IGNORE_FOES_INSIDE = 32
CAREFUL = SAFE_SPEED | MAX_ACCEL | MAX_DECEL | RIGHT_OF_WAY | RED_LIGHT


@dataclass(frozen=True)
class DriverProfile:
    """How an ordinary driver departs from SUMO's perfect one (Krauss model parameters).

    Attributes:
        sigma: driver imperfection in [0, 1] (random speed deviations).
        tau: desired time headway, s.
        action_step_s: how often the driver decides (a reaction delay), s.
        speed_factor: multiple of the speed limit the driver wants.
        impatience: in [0, 1]: how far the driver accepts smaller gaps after waiting.
    """

    sigma: float = 0.5
    tau: float = 1.0
    action_step_s: float = 0.0  # 0: every simulation step
    speed_factor: float = 1.0
    impatience: float = 0.0


@dataclass(frozen=True)
class Phase:
    """One stretch of a conflict driver's script, until scenario time ``until_s``.

    ``speed``: hold this speed (m/s), changing to it at no more than ``decel`` m/s^2 where
    that is given (0 brakes to a stop and stands); None hands the vehicle to SUMO.
    ``speed_mode``: the SUMO checks the driver regards meanwhile (bits as :data:`CAREFUL`);
    turning one off is how an offender offends.
    """

    until_s: float
    speed: float | None = None
    speed_mode: int = CAREFUL
    decel: float = 0.0
    lane_changes: bool = True  # False: the driver keeps its lane (SUMO's lane-change mode 0)
    # A lead-in: the driver holds ``speed`` from its departure, and how far it is behind that
    # schedule when the phase ends is recorded (``SimResult.lags``).
    lead_in: bool = False
    # After a lead-in: the time by which this phase makes up the lead-in's lag, its speed
    # changed by lag / time left, by at most ``CATCH_UP`` of itself.
    due_s: float | None = None


CATCH_UP = 0.4


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle to insert: route edges, departure time (s, after pre-roll) and how it drives."""

    vid: str
    edges: tuple[str, ...]
    depart: float
    vtype: str = "car"
    speed: float | None = None  # constant speed with safety checks off; None drives normally
    route_id: str = ""
    color: tuple[int, int, int] = (200, 200, 200)
    driver: DriverProfile | None = None  # None: SUMO's own driver for the type
    phases: tuple[Phase, ...] = ()  # a conflict driver's script; after the last, SUMO drives


@dataclass
class SimResult:
    """Per recorded step: time and the state of every vehicle in the network.

    ``states[k]`` holds rows ``(vid index, x, y, heading rad CCW from +x, speed m/s)`` of the
    vehicle *centres*; ``vids`` maps the index to the SUMO id.
    """

    times: FloatArray
    vids: list[str]
    states: list[FloatArray]
    collisions: list[tuple[float, str, str]] = field(default_factory=list)
    # Per traffic light, its state string (one letter per link) at every recorded step.
    signals: dict[str, list[str]] = field(default_factory=dict)
    # Per vehicle with a lead-in phase: metres behind its schedule when the phase ended.
    lags: dict[str, float] = field(default_factory=dict)


def _types_file(directory: Path) -> Path:
    lines = ["<additional>"]
    for t in VEHICLE_TYPES:
        vclass = "bus" if t.id == "bus" else "passenger"
        lines.append(
            f'  <vType id="{t.id}" vClass="{vclass}" length="{t.length}" width="{t.width}" '
            f'height="{t.height}" minGap="2.0" speedFactor="normc(1,0.1,0.7,1.3)" tau="1.0"/>'
        )
    lines.append("</additional>")
    path = directory / "vtypes.add.xml"
    path.write_text("\n".join(lines) + "\n")
    return path


def run_sumo(
    net: Network,
    specs: Sequence[VehicleSpec],
    duration: float,
    fps: float,
    seed: int,
    preroll: float = 0.0,
    collisions: bool = True,
) -> SimResult:
    """Run SUMO for ``preroll + duration`` seconds and record every step after the pre-roll.

    Times in ``specs`` and in the result are relative to the end of the pre-roll. With
    ``collisions=False`` vehicles pass through each other (for driving routes "alone" at once).
    """
    import libsumo as traci  # extra 'twin'

    from vtwin.twin.network import sumo_binary

    # libsumo looks for its XML schemas under SUMO_HOME; the wheel knows where they are.
    os.environ.setdefault("SUMO_HOME", str(Path(sumo_binary("sumo")).parents[1]))

    step = 1.0 / fps
    with tempfile.TemporaryDirectory(prefix="vtwin-sumo-") as tmp:
        types = _types_file(Path(tmp))
        traci.start(
            [
                "sumo",
                "-n",
                str(net.file),
                "-a",
                str(types),
                "--step-length",
                f"{step:.6f}",
                "--seed",
                str(seed),
                "--collision.action",
                "warn" if collisions else "none",
                "--collision.stoptime",
                "3",
                "--collision.check-junctions",
                "true",
                "--collision.mingap-factor",
                "0",
                "--time-to-teleport",
                "-1",
                "--no-step-log",
                "true",
                "--no-warnings",
                "true",
                "--default.action-step-length",
                f"{step:.6f}",
            ]
        )
        try:
            return _simulate(traci, specs, duration, step, preroll)
        finally:
            traci.close()


def _simulate(
    traci: Any, specs: Sequence[VehicleSpec], duration: float, step: float, preroll: float
) -> SimResult:
    tc = traci  # libsumo module
    pending = sorted(specs, key=lambda s: (s.depart, s.vid))
    fixed: dict[str, float] = {}
    vids: list[str] = []
    index: dict[str, int] = {}
    times, states = [], []
    collisions: list[tuple[float, str, str]] = []
    n_steps = int(round((preroll + duration) / step))
    added_routes: set[tuple[str, ...]] = set()
    scripts: dict[str, _Script] = {}
    lags: dict[str, float] = {}
    lights = sorted(tc.trafficlight.getIDList())
    signals: dict[str, list[str]] = {tls: [] for tls in lights}
    for k in range(n_steps + 1):
        t_rel = k * step - preroll
        while pending and pending[0].depart <= t_rel + 1e-9:
            s = pending.pop(0)
            rid = "r_" + "_".join(s.edges)
            if s.edges not in added_routes:
                tc.route.add(rid, list(s.edges))
                added_routes.add(s.edges)
            first = s.phases[0].speed if s.phases else None
            held = s.speed if s.speed is not None else first
            depart_speed = f"{held:.3f}" if held is not None else "max"
            tc.vehicle.add(
                s.vid,
                rid,
                typeID=s.vtype,
                depart="now",
                departLane="best",
                departPos="base",
                departSpeed=depart_speed,
            )
            tc.vehicle.setColor(s.vid, (*s.color, 255))
            if s.driver is not None:
                _apply_driver(tc, s.vid, s.driver, step)
            if s.speed is not None:
                tc.vehicle.setSpeedMode(s.vid, 0)
                tc.vehicle.setLaneChangeMode(s.vid, 0)
                tc.vehicle.setSpeed(s.vid, s.speed)
                fixed[s.vid] = s.speed
            if s.phases:
                scripts[s.vid] = _Script(list(s.phases), s.depart)
        for vid, script in list(scripts.items()):
            _run_script(tc, vid, script, t_rel, lags)
        tc.simulationStep()
        t_rel = (k + 1) * step - preroll
        for vid in tc.simulation.getArrivedIDList():
            scripts.pop(vid, None)  # its route ended before its script did
        for col in tc.simulation.getCollisions():
            collisions.append((t_rel, col.collider, col.victim))
            for v in (col.collider, col.victim):
                if v in fixed:  # hand it back to SUMO, which stops it after the crash
                    tc.vehicle.setSpeed(v, -1)
                    del fixed[v]
                if scripts.pop(v, None) is not None:  # the script ends with the crash
                    _hand_to_sumo(tc, v)  # which stops the vehicle
        if t_rel < -1e-9 or t_rel > duration - step / 2:
            continue  # frames at k / fps for 0 <= k < duration * fps
        rows = []
        for vid in tc.vehicle.getIDList():
            if vid not in index:
                index[vid] = len(vids)
                vids.append(vid)
            x, y = tc.vehicle.getPosition(vid)
            ang = math.radians(tc.vehicle.getAngle(vid))
            length = tc.vehicle.getLength(vid)
            # SUMO reports the front bumper; angle 0 is north, clockwise.
            cx, cy = x - 0.5 * length * math.sin(ang), y - 0.5 * length * math.cos(ang)
            heading = math.pi / 2 - ang
            rows.append((index[vid], cx, cy, heading, tc.vehicle.getSpeed(vid)))
        times.append(t_rel)
        states.append(np.asarray(rows, dtype=np.float64).reshape(-1, 5))
        for tls in lights:
            signals[tls].append(tc.trafficlight.getRedYellowGreenState(tls))
    return SimResult(np.asarray(times), vids, states, collisions, signals, lags)


def _apply_driver(tc: Any, vid: str, d: DriverProfile, step: float) -> None:
    tc.vehicle.setImperfection(vid, d.sigma)
    tc.vehicle.setTau(vid, d.tau)
    if d.action_step_s > 0:
        # A whole number of simulation steps, at least one.
        tc.vehicle.setActionStepLength(vid, max(1, round(d.action_step_s / step)) * step)
    tc.vehicle.setSpeedFactor(vid, d.speed_factor)
    tc.vehicle.setImpatience(vid, d.impatience)


@dataclass
class _Script:
    """A conflict driver's phases still to come, and the one applied last."""

    phases: list[Phase]
    depart: float
    applied: Phase | None = None


def _hand_to_sumo(tc: Any, vid: str) -> None:
    tc.vehicle.setSpeedMode(vid, CAREFUL)
    tc.vehicle.setSpeed(vid, -1)


def _run_script(tc: Any, vid: str, script: _Script, t_rel: float, lags: dict[str, float]) -> None:
    """Apply the phase of ``script`` that holds at ``t_rel`` (each phase once, on entry);
    where a lead-in ends, record in ``lags`` how far the vehicle is behind its schedule."""
    phases = script.phases
    while phases and t_rel >= phases[0].until_s - 1e-9:
        phases.pop(0)
    current = phases[0] if phases else None
    if current is script.applied:
        return
    last, script.applied = script.applied, current
    catch_up = 0.0
    if last is not None and last.lead_in and last.speed is not None:
        lag = (t_rel - script.depart) * last.speed - tc.vehicle.getDistance(vid)
        lags[vid] = lag
        if current is not None and current.speed and current.due_s is not None:
            extra = lag / max(current.due_s - t_rel, 0.5)
            catch_up = float(np.clip(extra, -CATCH_UP * current.speed, CATCH_UP * current.speed))
    if current is None:  # the script is over: SUMO drives
        _hand_to_sumo(tc, vid)
        return
    tc.vehicle.setSpeedMode(vid, current.speed_mode)
    if not current.lane_changes:
        tc.vehicle.setLaneChangeMode(vid, 0)
    if current.speed is None:
        tc.vehicle.setSpeed(vid, -1)
    else:
        if current.decel > 0:
            tc.vehicle.setDecel(vid, current.decel)
        tc.vehicle.setSpeed(vid, current.speed + catch_up)


def conflict_points(
    a: RoutePath,
    b: RoutePath,
    zone_center: tuple[float, float],
    zone_radius: float,
    max_gap: float = 1.0,
) -> tuple[float, float] | None:
    """Arc lengths where two manoeuvres' centre lines first come within ``max_gap`` in the zone.

    Returns ``None`` for manoeuvres that do not conflict there (or that share their entry,
    where the conflict would be a rear-end, not a crossing or merge).
    """
    if np.hypot(*(a.points[0] - b.points[0])) < 1.0:
        return None
    d = np.hypot(*(a.points[:, None, :] - b.points[None, :, :]).transpose(2, 0, 1))
    c = np.asarray(zone_center)
    in_a = np.hypot(*(a.points - c).T) <= zone_radius
    in_b = np.hypot(*(b.points - c).T) <= zone_radius
    d[~in_a, :] = np.inf
    d[:, ~in_b] = np.inf
    hits = np.argwhere(d <= max_gap)
    if not len(hits):
        return None
    # The first meeting along route a (a merge shares everything after it).
    i, j = hits[np.lexsort((hits[:, 1], hits[:, 0]))][0]
    return float(a.arc[i]), float(b.arc[j])


def manoeuvre_path(net: Network, m: Manoeuvre) -> RoutePath:
    """The centre line of a manoeuvre as a path (true geometry, for scripting only)."""
    from vtwin.common.geometry import resample_polyline

    return RoutePath(m.id, resample_polyline(net.route_shape(list(m.edges)), 0.5))
