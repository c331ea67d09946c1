"""A site's rules of the road, per pair of paths: who must yield to whom, and where.

For every pair of paths that conflict (they cross, or merge into one lane) a
:class:`PathConflict` gives the conflict point's arc length along each, the junction, and who
yields there by the junction's priorities (signals aside); for every path and junction it passes
a :class:`PathLink` gives the stop line's arc length and, at a signalised junction, the traffic
light and the index of the path's link in that light's state string. Arc lengths are along the
site's own path map (metres from each path's first point), so the rules are stored with it
(``paths.json``, key ``rules``). The twin derives them from the SUMO network
(:mod:`vtwin.twin.rules`); for a real site they can be written by hand. A site without rules
works as before: every conflict is judged by the forecast alone.

Signal letters are SUMO's: ``G`` protected green, ``g`` green that must yield, ``y`` yellow,
``r`` red, ``o``/``O`` off (the junction's priorities apply).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "CONFLICT_KINDS",
    "PathConflict",
    "PathLink",
    "RulesError",
    "SiteRules",
]

CONFLICT_KINDS = ("crossing", "merging")
STOP_LETTERS = "ryYu"  # red, yellow, red-yellow: the stream must stop (if it still can)


def _stops(letter: str | None) -> bool:
    return letter is not None and letter != "" and letter in STOP_LETTERS


class RulesError(ValueError):
    """A rules document is malformed; the message names the entry."""


@dataclass(frozen=True)
class PathLink:
    """Where a path passes one junction.

    Attributes:
        node: junction id.
        stop_s: arc length of the stop line (where the approach lane ends), metres.
        tls: traffic light controlling the link, or None.
        link: the link's index in that light's state string.
    """

    node: str
    stop_s: float
    tls: str | None = None
    link: int | None = None


@dataclass(frozen=True)
class PathConflict:
    """Two paths that cross or merge at ``node``: ``s_a`` and ``s_b`` are the conflict point's
    arc lengths along each; ``yields`` is ``"a"``, ``"b"`` or None (neither, by the junction's
    priorities: signals may still decide)."""

    a: str
    b: str
    kind: str
    s_a: float
    s_b: float
    node: str = ""
    yields: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in CONFLICT_KINDS:
            raise RulesError(f"conflict {self.a}/{self.b}: kind must be one of {CONFLICT_KINDS}")
        if self.yields not in (None, "a", "b"):
            raise RulesError(f"conflict {self.a}/{self.b}: yields must be 'a', 'b' or null")

    def swapped(self) -> PathConflict:
        """The same conflict seen from ``b``."""
        y = {"a": "b", "b": "a"}.get(self.yields or "")
        return PathConflict(self.b, self.a, self.kind, self.s_b, self.s_a, self.node, y)


@dataclass(frozen=True)
class SiteRules:
    """Conflicts between paths, each path's junction links, and how often each path was seen
    (``turn_counts``: traversals from path building plus finished live tracks; the prior of
    the route posterior)."""

    conflicts: tuple[PathConflict, ...] = ()
    links: dict[str, tuple[PathLink, ...]] = field(default_factory=dict)
    turn_counts: dict[str, float] = field(default_factory=dict)
    _by_pair: dict[tuple[str, str], PathConflict] = field(
        init=False, repr=False, compare=False, default_factory=dict
    )

    def __post_init__(self) -> None:
        for c in self.conflicts:
            self._by_pair[(c.a, c.b)] = c
            self._by_pair[(c.b, c.a)] = c.swapped()

    def __bool__(self) -> bool:
        return bool(self.conflicts)

    def conflict(self, a: str, b: str) -> PathConflict | None:
        """The conflict of path ``a`` with path ``b``, seen from ``a`` (None: they do not)."""
        return self._by_pair.get((a, b))

    def link(self, path: str, node: str) -> PathLink | None:
        """Path ``path``'s link at junction ``node``."""
        for ln in self.links.get(path, ()):
            if ln.node == node:
                return ln
        return None

    def signal(self, path: str, node: str, signals: Mapping[str, str] | None) -> str | None:
        """The signal letter path ``path`` has at ``node`` now (None: unsignalised or unknown)."""
        ln = self.link(path, node)
        if ln is None or ln.tls is None or ln.link is None or not signals:
            return None
        state = signals.get(ln.tls)
        if state is None or not (0 <= ln.link < len(state)):
            return None
        return state[ln.link]

    def must_stop(self, path: str, node: str, signals: Mapping[str, str] | None) -> bool:
        """Whether ``path``'s signal at ``node`` shows red or yellow now (False: another
        letter, unsignalised, or the phase unknown)."""
        return _stops(self.signal(path, node, signals))

    def must_yield(
        self, c: PathConflict, signals: Mapping[str, str] | None = None
    ) -> tuple[bool, bool]:
        """Whether ``c.a`` and whether ``c.b`` must stop or yield at ``c`` now: a red or
        yellow signal, a permissive green ``g`` against a protected ``G``, else the
        junction's priorities (also where the phase is unknown)."""
        sa, sb = self.signal(c.a, c.node, signals), self.signal(c.b, c.node, signals)
        stop_a, stop_b = _stops(sa), _stops(sb)
        if stop_a or stop_b:
            return stop_a, stop_b
        if sa == "g" and sb == "G":
            return True, False
        if sa == "G" and sb == "g":
            return False, True
        if sa == "G" and sb == "G":
            return False, False
        return c.yields == "a", c.yields == "b"

    # ---- persistence -------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return {
            "conflicts": [
                {
                    "a": c.a,
                    "b": c.b,
                    "kind": c.kind,
                    "s_a": round(c.s_a, 3),
                    "s_b": round(c.s_b, 3),
                    "node": c.node,
                    "yields": c.yields,
                }
                for c in self.conflicts
            ],
            "links": {
                p: [
                    {"node": ln.node, "stop_s": round(ln.stop_s, 3), "tls": ln.tls, "link": ln.link}
                    for ln in lns
                ]
                for p, lns in sorted(self.links.items())
            },
            "turn_counts": dict(sorted(self.turn_counts.items())),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], paths: set[str] | None = None) -> SiteRules:
        """Rules from their document; ``paths``: the path ids they must refer to."""

        def known(p: Any, where: str) -> str:
            if not isinstance(p, str):
                raise RulesError(f"rules: {where} must be a path id (string)")
            if paths is not None and p not in paths:
                raise RulesError(f"rules: {where} names path {p!r}, which the map does not have")
            return p

        def num(v: Any, where: str) -> float:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise RulesError(f"rules: {where} must be a number, got {v!r}")
            return float(v)

        if not isinstance(d, Mapping):
            raise RulesError("rules must be a mapping with 'conflicts' and 'links'")
        conflicts = []
        for k, c in enumerate(d.get("conflicts", [])):
            w = f"conflicts[{k}]"
            if not isinstance(c, Mapping):
                raise RulesError(f"rules: {w} must be a mapping")
            try:
                conflicts.append(
                    PathConflict(
                        known(c.get("a"), f"{w}.a"),
                        known(c.get("b"), f"{w}.b"),
                        str(c.get("kind", "crossing")),
                        num(c.get("s_a"), f"{w}.s_a"),
                        num(c.get("s_b"), f"{w}.s_b"),
                        str(c.get("node", "")),
                        c.get("yields"),
                    )
                )
            except RulesError as exc:
                raise RulesError(f"rules: {w}: {exc}") from None
        links: dict[str, tuple[PathLink, ...]] = {}
        raw_links = d.get("links", {})
        if not isinstance(raw_links, Mapping):
            raise RulesError("rules: links must map path ids to lists")
        for p, lns in raw_links.items():
            known(p, f"links key {p!r}")
            out = []
            for k, ln in enumerate(lns):
                w = f"links[{p!r}][{k}]"
                if not isinstance(ln, Mapping):
                    raise RulesError(f"rules: {w} must be a mapping")
                link = ln.get("link")
                if link is not None and (isinstance(link, bool) or not isinstance(link, int)):
                    raise RulesError(f"rules: {w}.link must be an integer or null")
                out.append(
                    PathLink(
                        str(ln.get("node", "")),
                        num(ln.get("stop_s"), f"{w}.stop_s"),
                        None if ln.get("tls") is None else str(ln.get("tls")),
                        link,
                    )
                )
            links[p] = tuple(out)
        counts = {
            known(p, f"turn_counts key {p!r}"): num(v, f"turn_counts[{p!r}]")
            for p, v in dict(d.get("turn_counts", {})).items()
        }
        return cls(tuple(conflicts), links, counts)
