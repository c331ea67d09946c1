"""SUMO road networks: our default four-zone town, netconvert, and a reader for any .net.xml.

The reader keeps what the twin needs: every lane's shape and width (internal junction lanes
too), junction shapes, and the connections that say which edge leads to which through which
internal lane. Coordinates are SUMO's network coordinates in metres, which are our site frame.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "NETGENERATE_ARGS",
    "SignalProgram",
    "add_parser",
    "run",
    "generate_network",
    "Connection",
    "Edge",
    "Junction",
    "Lane",
    "Network",
    "NetworkError",
    "build_default_network",
    "sumo_binary",
]

FloatArray = NDArray[np.float64]


class NetworkError(ValueError):
    """A network file that cannot be used; names the file and the problem."""


def sumo_binary(name: str) -> str:
    """Path of a SUMO tool (``sumo``, ``netconvert``, ``netgenerate``) from the SUMO wheel."""
    try:
        import sumo  # the eclipse-sumo wheel (extra 'twin')
    except ImportError as exc:
        raise RuntimeError(
            "SUMO is not installed: pip install -e '.[twin]' (eclipse-sumo, libsumo)"
        ) from exc
    path = Path(sumo.SUMO_HOME) / "bin" / name
    if not path.exists():
        raise RuntimeError(f"SUMO tool {name!r} not found at {path}")
    return str(path)


def _shape(text: str | None) -> FloatArray:
    if not text:
        return np.zeros((0, 2))
    pts = [tuple(map(float, p.split(",")[:2])) for p in text.split()]
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True)
class Lane:
    """One lane: id, index within its edge, width (m), speed limit (m/s), shape ``(N, 2)``."""

    id: str
    edge: str
    index: int
    width: float
    speed: float
    length: float
    shape: FloatArray


@dataclass(frozen=True)
class Edge:
    """A normal (non-internal) edge between two junctions."""

    id: str
    from_node: str
    to_node: str
    lanes: tuple[Lane, ...]

    @property
    def shape(self) -> FloatArray:
        """Shape of the rightmost lane."""
        return self.lanes[0].shape


@dataclass(frozen=True)
class Junction:
    """A junction: id, type, centre and outline ``(N, 2)``."""

    id: str
    type: str
    xy: tuple[float, float]
    shape: FloatArray
    inc_lanes: tuple[str, ...] = ()
    # Per link index of the junction: SUMO's <request> ``(response, foes)`` bit strings, the
    # character at ``len - 1 - j`` standing for link j.
    requests: tuple[tuple[str, str], ...] = ()

    def must_yield(self, i: int, j: int) -> bool:
        """Whether link ``i`` of this junction yields to link ``j`` (its response bit)."""
        return _bit(self.requests, i, j, 0)

    def are_foes(self, i: int, j: int) -> bool:
        """Whether links ``i`` and ``j`` of this junction conflict (the foes bit)."""
        return _bit(self.requests, i, j, 1)


def _bit(requests: tuple[tuple[str, str], ...], i: int, j: int, which: int) -> bool:
    if not (0 <= i < len(requests)):
        return False
    bits = requests[i][which]
    return 0 <= j < len(bits) and bits[len(bits) - 1 - j] == "1"


@dataclass(frozen=True)
class Connection:
    """Lane ``from_edge_fromLane`` leads to ``to_edge_toLane`` through internal lane ``via``.

    ``state`` is SUMO's link state without signals: ``M`` major (has the right of way), ``m``
    minor (yields), ``=`` all-way stop, ``s`` stop sign, ``w`` (right-before-left), ``Z``
    zipper; at a signalised junction ``O``/``o`` (the same, when the signal is off), with
    ``tl`` the traffic light and ``link_index`` its index in the signal's state string.
    """

    from_edge: str
    to_edge: str
    from_lane: int
    to_lane: int
    via: str | None
    direction: str
    state: str = "M"
    tl: str | None = None
    link_index: int | None = None
    junction_index: int | None = None


@dataclass(frozen=True)
class SignalProgram:
    """A traffic light's fixed-time program: ``phases`` of ``(duration s, state)``, one state
    letter per link index (SUMO's ``rugGyYuoO``: ``G`` protected green, ``g`` green that
    yields, ``y`` yellow, ``r`` red), shifted by ``offset`` seconds."""

    id: str
    offset: float
    phases: tuple[tuple[float, str], ...]

    @property
    def cycle_s(self) -> float:
        return float(sum(d for d, _ in self.phases))

    def state_at(self, t: float) -> str:
        """The state string at simulation time ``t`` (seconds since the simulation began)."""
        pos = (t - self.offset) % self.cycle_s
        for duration, state in self.phases:
            if pos < duration:
                return state
            pos -= duration
        return self.phases[-1][1]


@dataclass
class Network:
    """What the twin uses of a SUMO network."""

    file: Path
    edges: dict[str, Edge] = field(default_factory=dict)
    internal_lanes: dict[str, Lane] = field(default_factory=dict)
    # Internal lanes chain through <connection from=":J_0" ... via=":J_1_0"> entries.
    internal_next: dict[str, str] = field(default_factory=dict)
    junctions: dict[str, Junction] = field(default_factory=dict)
    connections: list[Connection] = field(default_factory=list)
    signals: dict[str, SignalProgram] = field(default_factory=dict)

    @classmethod
    def load(cls, file: str | Path) -> Network:
        """Read a ``.net.xml``; raises :class:`NetworkError` naming the file."""
        path = Path(file)
        try:
            root = ET.parse(path).getroot()
        except (OSError, ET.ParseError) as exc:
            raise NetworkError(f"{path}: cannot read SUMO network: {exc}") from None
        if root.tag != "net":
            raise NetworkError(f"{path}: not a SUMO network (root element <{root.tag}>)")
        net = cls(file=path)
        for e in root.iter("edge"):
            internal = e.get("function") == "internal"
            lanes = []
            for ln in e.iter("lane"):
                lane = Lane(
                    id=ln.get("id", ""),
                    edge=e.get("id", ""),
                    index=int(ln.get("index", "0")),
                    width=float(ln.get("width", "3.2")),
                    speed=float(ln.get("speed", "13.89")),
                    length=float(ln.get("length", "0")),
                    shape=_shape(ln.get("shape")),
                )
                if len(lane.shape) >= 2:
                    lanes.append(lane)
            if internal:
                for lane in lanes:
                    net.internal_lanes[lane.id] = lane
            elif lanes:
                eid = e.get("id", "")
                net.edges[eid] = Edge(
                    eid,
                    e.get("from", ""),
                    e.get("to", ""),
                    tuple(sorted(lanes, key=lambda x: x.index)),
                )
        for j in root.iter("junction"):
            if j.get("type") == "internal":
                continue
            reqs = sorted(
                (int(r.get("index", "0")), r.get("response", ""), r.get("foes", ""))
                for r in j.iter("request")
            )
            net.junctions[j.get("id", "")] = Junction(
                id=j.get("id", ""),
                type=j.get("type", ""),
                xy=(float(j.get("x", "0")), float(j.get("y", "0"))),
                shape=_shape(j.get("shape")),
                inc_lanes=tuple((j.get("incLanes") or "").split()),
                requests=tuple((resp, foes) for _, resp, foes in reqs),
            )
        for c in root.iter("connection"):
            fe, te = c.get("from", ""), c.get("to", "")
            via = c.get("via")
            if fe.startswith(":") and via:
                net.internal_next[f"{fe}_{c.get('fromLane', '0')}"] = via
            if fe in net.edges and te in net.edges:
                net.connections.append(
                    Connection(
                        from_edge=fe,
                        to_edge=te,
                        from_lane=int(c.get("fromLane", "0")),
                        to_lane=int(c.get("toLane", "0")),
                        via=c.get("via"),
                        direction=c.get("dir", "s"),
                        state=c.get("state", "M"),
                        tl=c.get("tl"),
                        link_index=int(c.get("linkIndex", "-1")) if c.get("tl") else None,
                    )
                )
        net.connections = _with_junction_indices(net)
        for tl in root.iter("tlLogic"):
            phases = tuple(
                (float(ph.get("duration", "0")), ph.get("state", "")) for ph in tl.iter("phase")
            )
            if phases and sum(d for d, _ in phases) > 0:
                tid = tl.get("id", "")
                net.signals.setdefault(
                    tid, SignalProgram(tid, float(tl.get("offset", "0")), phases)
                )
        if not net.edges:
            raise NetworkError(f"{path}: network has no drivable edges")
        return net

    def node_of(self, c: Connection) -> Junction:
        """The junction a connection passes through."""
        return self.junctions[self.edges[c.from_edge].to_node]

    def successors(self, edge: str) -> list[str]:
        """Edges reachable from ``edge`` through one junction, in file order, unique."""
        out: list[str] = []
        for c in self.connections:
            if c.from_edge == edge and c.to_edge not in out:
                out.append(c.to_edge)
        return out

    def connection(self, a: str, b: str) -> Connection | None:
        """A connection from edge ``a`` to edge ``b`` (lowest lanes first)."""
        best = None
        for c in self.connections:
            if (
                c.from_edge == a
                and c.to_edge == b
                and (best is None or (c.from_lane, c.to_lane) < (best.from_lane, best.to_lane))
            ):
                best = c
        return best

    def route_shape(self, edges: list[str]) -> FloatArray:
        """Centre line of a route: lane shapes joined through the internal junction lanes."""
        parts: list[FloatArray] = []
        for k, eid in enumerate(edges):
            edge = self.edges[eid]
            lane = edge.lanes[0]
            if k + 1 < len(edges):
                c = self.connection(eid, edges[k + 1])
                if c is not None:
                    lane = edge.lanes[min(c.from_lane, len(edge.lanes) - 1)]
                    parts.append(lane.shape)
                    via = c.via
                    seen = 0
                    while via and via in self.internal_lanes and seen < 8:
                        parts.append(self.internal_lanes[via].shape)
                        via = self.internal_next.get(via)
                        seen += 1
                    continue
            parts.append(lane.shape)
        pts = np.vstack(parts)
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-6])
        return np.asarray(pts[keep], dtype=np.float64)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Lower-left and upper-right corners of all lanes."""
        pts = np.vstack([ln.shape for e in self.edges.values() for ln in e.lanes])
        return pts.min(axis=0), pts.max(axis=0)


# ---- the default site ---------------------------------------------------------------------------

LANE_WIDTH = 3.2
SPEED = 13.89  # 50 km/h


def _with_junction_indices(net: Network) -> list[Connection]:
    """Connections with their index in their junction's ``<request>`` list: SUMO numbers a
    junction's links by incoming lane (``incLanes`` order), then in file order of each lane's
    connections (as sumolib's ``Node.getLinkIndex``)."""
    by_lane: dict[str, list[int]] = {}
    for k, c in enumerate(net.connections):
        by_lane.setdefault(f"{c.from_edge}_{c.from_lane}", []).append(k)
    index: dict[int, int] = {}
    for jn in net.junctions.values():
        n = 0
        for lane in jn.inc_lanes:
            for k in by_lane.get(lane, []):
                if net.edges[net.connections[k].from_edge].to_node == jn.id:
                    index[k] = n
                    n += 1
    return [replace(c, junction_index=index.get(k)) for k, c in enumerate(net.connections)]


def _arc(c: tuple[float, float], r: float, a0: float, a1: float, n: int = 8) -> str:
    angles = np.radians(np.linspace(a0, a1, n + 2)[1:-1])
    return " ".join(f"{c[0] + r * math.cos(a):.2f},{c[1] + r * math.sin(a):.2f}" for a in angles)


def _default_plain_xml() -> tuple[str, str]:
    """Nodes and edges of our town: signalised crossroads A, priority T-junction B,
    roundabout C, curved merge D, joined by roads so traffic drives from zone to zone."""
    rc, rr = (150.0, 150.0), 16.0
    ring = {"Cs": 270.0, "Ce": 0.0, "Cn": 90.0, "Cw": 180.0}
    nodes = {
        "A": (0.0, 0.0, "traffic_light"),
        "Aw": (-150.0, 0.0, "priority"),
        "As": (0.0, -150.0, "priority"),
        "B": (150.0, 0.0, "priority"),
        "Be": (300.0, 0.0, "priority"),
        "D": (0.0, 150.0, "priority"),
        "Dw": (-150.0, 150.0, "priority"),
        "Cee": (300.0, 150.0, "priority"),
        "Cnn": (150.0, 300.0, "priority"),
    }
    for name, ang in ring.items():
        a = math.radians(ang)
        nodes[name] = (rc[0] + rr * math.cos(a), rc[1] + rr * math.sin(a), "priority")
    nod = ["<nodes>"]
    for nid, (x, y, typ) in nodes.items():
        nod.append(f'  <node id="{nid}" x="{x:.2f}" y="{y:.2f}" type="{typ}"/>')
    nod.append("</nodes>")

    def two_way(a: str, b: str, prio: int = 2, shape: str = "") -> list[str]:
        s = f' shape="{shape}"' if shape else ""
        rs = f' shape="{" ".join(reversed(shape.split()))}"' if shape else ""
        return [
            f'  <edge id="{a}2{b}" from="{a}" to="{b}" priority="{prio}" numLanes="1" '
            f'speed="{SPEED}" width="{LANE_WIDTH}"{s}/>',
            f'  <edge id="{b}2{a}" from="{b}" to="{a}" priority="{prio}" numLanes="1" '
            f'speed="{SPEED}" width="{LANE_WIDTH}"{rs}/>',
        ]

    edg = ["<edges>"]
    edg += two_way("Aw", "A") + two_way("As", "A")
    edg += two_way("A", "B", prio=3) + two_way("B", "Be", prio=3)  # B: E-W main road
    edg += two_way("B", "Cs", prio=1)  # the T-junction's minor arm leads north to C
    edg += two_way("Cw", "D", prio=3) + two_way("D", "Dw", prio=3)
    edg += two_way("Ce", "Cee") + two_way("Cn", "Cnn")
    # The curved merge: a one-way ramp from A bends north-east, then merges into the
    # westbound main road at D from the south-east.
    ramp = "8.00,40.00 22.00,80.00 30.00,110.00 22.00,135.00"
    edg.append(
        f'  <edge id="A2D" from="A" to="D" priority="1" numLanes="1" speed="{SPEED}" '
        f'width="{LANE_WIDTH}" shape="{ramp}"/>'
    )
    # Roundabout ring, counter-clockwise (right-hand traffic).
    order = ["Cs", "Ce", "Cn", "Cw"]
    for k, na in enumerate(order):
        nb = order[(k + 1) % 4]
        a0, a1 = ring[na], ring[nb] if ring[nb] > ring[na] else ring[nb] + 360.0
        edg.append(
            f'  <edge id="{na}2{nb}" from="{na}" to="{nb}" priority="4" numLanes="1" '
            f'speed="8.0" width="{LANE_WIDTH}" shape="{_arc(rc, rr, a0, a1)}"/>'
        )
    edg.append(
        f'  <roundabout nodes="{" ".join(order)}" '
        f'edges="{" ".join(f"{a}2{order[(k + 1) % 4]}" for k, a in enumerate(order))}"/>'
    )
    edg.append("</edges>")
    return "\n".join(nod) + "\n", "\n".join(edg) + "\n"


def build_default_network(out_dir: Path) -> Path:
    """Write our town's plain XML and build ``town.net.xml`` with netconvert (deterministic)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    nod, edg = _default_plain_xml()
    (out_dir / "town.nod.xml").write_text(nod)
    (out_dir / "town.edg.xml").write_text(edg)
    net = out_dir / "town.net.xml"
    cmd = [
        sumo_binary("netconvert"),
        "--node-files",
        str(out_dir / "town.nod.xml"),
        "--edge-files",
        str(out_dir / "town.edg.xml"),
        "--output-file",
        str(net),
        "--no-turnarounds",
        "true",
        "--offset.disable-normalization",
        "true",
        "--junctions.corner-detail",
        "8",
        "--tls.default-type",
        "static",
        "--no-warnings",
        "true",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise NetworkError(f"netconvert failed for the default network: {res.stderr.strip()}")
    # netconvert stamps the date in a comment; drop comments so the file is reproducible.
    text = net.read_text()
    while "<!--" in text:
        a = text.index("<!--")
        b = text.index("-->", a) + 3
        text = text[:a] + text[b:]
    net.write_text(text)
    return net


# netgenerate arguments of the generated networks we test and train on ("rand" takes a seed).
NETGENERATE_ARGS: dict[str, list[str]] = {
    # One signalised crossroads with four 120 m arms: the cameras go round it.
    "crossing": [
        "--grid",
        "--grid.number",
        "1",
        "--grid.attach-length",
        "120",
        "--default-junction-type",
        "traffic_light",
        "--tls.default-type",
        "static",
    ],
    "grid": ["--grid", "--grid.number", "3", "--grid.length", "120"],
    "spider": [
        "--spider",
        "--spider.arm-number",
        "5",
        "--spider.circle-number",
        "3",
        "--spider.space-radius",
        "80",
    ],
    "rand": [
        "--rand",
        "--rand.iterations",
        "40",
        "--rand.min-distance",
        "90",
        "--rand.max-distance",
        "160",
        "--rand.min-angle",
        "60",
    ],
}


def generate_network(kind: str, out: Path, seed: int = 0) -> Path:
    """A SUMO network made by netgenerate (``crossing``, ``grid``, ``spider`` or ``rand``),
    written to ``out``."""
    if kind not in NETGENERATE_ARGS:
        raise ValueError(
            f"unknown network kind {kind!r}; expected one of {sorted(NETGENERATE_ARGS)}"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        [
            sumo_binary("netgenerate"),
            *NETGENERATE_ARGS[kind],
            "--seed",
            str(seed),
            "--no-turnarounds",
            "true",
            "-o",
            str(out),
            "--no-warnings",
            "true",
        ],
        check=True,
        capture_output=True,
    )
    return out


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "net",
        help="a SUMO network from netgenerate (one signalised crossing, grid, spider or rand) "
        "for --net",
    )
    p.add_argument("--kind", choices=tuple(NETGENERATE_ARGS), default="rand")
    p.add_argument("--seed", type=int, default=0, help="netgenerate's random seed")
    p.add_argument("--out", type=Path, required=True, help=".net.xml file to write")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print(f"wrote {generate_network(args.kind, args.out, args.seed)}")
    return 0
