"""Scoring a method on a scenario against its truth, and a method over a suite.

A warning is a tick where a pair's ``p`` is at least the alarm threshold. Tracks are mapped to
true vehicles frame by frame (Hungarian, within ``MATCH_M``), so a warning names a true pair. A
true collision counts when its contact point is inside some camera's view; it is *detected*
when its pair was warned before first contact; lead time is contact time minus first warning.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vtwin.common.detection import DetectorConfig
from vtwin.common.evaluation import (
    CollisionOutcome,
    DetectionScorer,
    TrackingScorer,
    assign_frame,
    min_time_to_collision,
    post_encroachment,
    summarise_collisions,
)
from vtwin.common.geometry import apply_homography
from vtwin.common.paths import PathMap
from vtwin.common.pipeline import TickResult
from vtwin.common.site import SiteConfig
from vtwin.harness.methods import Method, make_method
from vtwin.harness.observations import Observation
from vtwin.twin.truth import MIN_VISIBLE, ScenarioTruth, contact_radius

__all__ = [
    "BRIEF",
    "GHOST_KINDS",
    "GHOST_M",
    "MATCH_M",
    "SWEEP",
    "MethodTotals",
    "ScenarioRun",
    "by_kind",
    "false_alarm_causes",
    "seen_in_time",
    "detection_summary",
]

MATCH_M = 3.0
# Two true courses within this of each other share a spot: a false pair whose courses never do
# was warned of a route one of them did not take, or of a meeting one of them never reached (it
# stopped short, or the twin removed it at its route's end; docs/risk.md, "Where the false
# alarms come from"); one whose courses did is a conflict one of them gave way in.
PET_M = 1.5
# A pair whose true courses met (within PET_M) and came under either of these was a serious
# conflict by the usual measures (forward-collision-warning tests want a warning by a time to
# collision of 2.1 s; a PET under 1 s is a near collision): a warning there is defensible, and
# ``false_alarm_rate_without_conflicts`` leaves such pairs out. The targets count them all.
CONFLICT_TTC_S = 2.1
CONFLICT_PET_S = 1.0
# A track of no vehicle within this of a true vehicle is taken to be that vehicle's (m).
GHOST_M = 6.0
# A false pair's true vehicle that the twin removed while a camera saw it (SUMO ends a route on
# the edge into the next junction), from this long before the first warning to VANISH_S after.
VANISH_S = 4.0
VANISH_BEFORE_S = 0.5
# A scripted near miss shows itself when its offender brakes harder than this (m/s^2, its true
# speed's slope over three frames), from BRAKE_FROM_S before the planned meeting on: until then
# it holds the same course as the crash it was made beside, and a warning of it is one no
# method could hold back without holding back the crash's (docs/risk.md, "When the near miss
# shows itself").
REVEAL_DECEL = 2.0
BRAKE_FROM_S = 5.0
# What a track of no true vehicle was, when first warned (see ScenarioRun.ghost_kind).
GHOST_KINDS = ("twin", "off", "unseen", "phantom")


def _visible(site: SiteConfig, xy: tuple[float, float]) -> bool:
    for c in site.cameras:
        h = np.linalg.inv(c.image_to_world())
        uv = apply_homography(h, np.array([xy]))[0]
        if 0 <= uv[0] < c.image_size[0] and 0 <= uv[1] < c.image_size[1]:
            return True
    return False


@dataclass
class ScenarioRun:
    """One method on one scenario: steps it on each observation and scores it as it goes."""

    site: SiteConfig
    path_map: PathMap
    info: dict[str, Any]
    truth: ScenarioTruth
    alarm_p: float
    method: str = "ours"
    min_visible: float = MIN_VISIBLE
    keep_ticks: bool = False
    scorer: TrackingScorer = field(default_factory=lambda: TrackingScorer(max_dist=MATCH_M))
    outcome: CollisionOutcome = field(init=False)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    ticks: dict[int, TickResult] = field(default_factory=dict)
    # The conflict kind the method gave each pair when first warned.
    warn_kind: dict[tuple[int, int], str] = field(default_factory=dict)
    # Per truth vehicle, the first time a camera saw it (``min_visible``), and the first time
    # a confirmed track was matched to it.
    first_seen: dict[int, float] = field(default_factory=dict)
    first_tracked: dict[int, float] = field(default_factory=dict)
    # Per truth vehicle, the last time a camera saw it.
    last_seen: dict[int, float] = field(default_factory=dict)
    # Per falsely warned pair with a track of no vehicle: what each such track was then.
    ghosts: dict[tuple[int, int], list[str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        vindex = {v.vid: k for k, v in enumerate(self.truth.vehicles)}
        contacts = {}
        for c in self.info["collisions"]:
            if _visible(self.site, (c["at"][0], c["at"][1])):
                a, b = sorted(vindex[i] for i in c["ids"])
                contacts[(a, b)] = float(c["t"])
        self.outcome = CollisionOutcome(self.info["id"], self.info["label"], contacts)
        self._method: Method | None = None

    def method_pipeline(self) -> Method:
        """The method's pipeline, made on first use (a worker process's results go back to
        the driver without it: see :meth:`results_only`)."""
        if self._method is None:
            self._method = make_method(self.method, self.site, self.path_map, self.truth.fps)
        return self._method

    def results_only(self) -> ScenarioRun:
        """This run without its pipeline (which stays in the worker process)."""
        self._method = None
        return self

    def step(self, obs: Observation) -> TickResult:
        """This method's tick on one observation, scored."""
        t0 = time.perf_counter()
        tick = self.method_pipeline().step(obs.t, obs.pts, obs.seen_by, self.signals(obs.k))
        total = (time.perf_counter() - t0) * 1e3
        self.score(obs.k, obs.t, tick)
        for name, ms in tick.stage_ms.items():
            self.stage_ms.setdefault(name, []).append(ms)
        self.stage_ms.setdefault("method_total", []).append(total)
        if self.keep_ticks:
            self.ticks[obs.k] = tick
        return tick

    def signals(self, k: int) -> dict[str, str]:
        """Signal states at frame ``k``, as a controller feed would give them."""
        return {tls: states[k] for tls, states in self.truth.signals.items() if k < len(states)}

    def observable(self, k: int) -> set[int]:
        """Truth vehicles at least ``min_visible`` visible in some camera at frame ``k``."""
        seen: set[int] = set()
        for ci in range(len(self.site.cameras)):
            vidx, cam_boxes = self.truth.boxes(k, ci)
            seen |= {int(v) for v in vidx[cam_boxes[:, 4] >= self.min_visible]}
        return seen

    def score(self, k: int, t: float, tick: TickResult) -> dict[int, int]:
        """Score one tick against frame ``k`` of the truth; returns track id -> truth index."""
        truth, out, alarm = self.truth, self.outcome, self.alarm_p
        observable = self.observable(k)
        for v in observable:
            self.first_seen.setdefault(v, float(t))
            self.last_seen[v] = float(t)
        vi, pose = truth.frame(k)
        obs = np.array([int(v) in observable for v in vi], dtype=bool)
        g_ids, g_xy = vi[obs].astype(np.int64), pose[obs, :2]
        live = tick.tracks.confirmed
        t_ids, t_xy = tick.tracks.ids[live], tick.tracks.xy[live]
        self.scorer.update(g_ids, g_xy, t_ids, t_xy)
        out.vehicle_minutes += len(g_ids) / truth.fps / 60.0
        r, c = assign_frame(g_xy, t_xy, MATCH_M)
        to_truth = {int(t_ids[cc]): int(g_ids[rr]) for rr, cc in zip(r, c, strict=True)}
        for v in to_truth.values():
            self.first_tracked.setdefault(v, float(t))
        for risk in tick.risks:
            # An unmatched track stands for no true vehicle: name it by a negative id.
            ta = to_truth.get(risk.ids[0], -risk.ids[0])
            tb = to_truth.get(risk.ids[1], -risk.ids[1])
            pair = (min(ta, tb), max(ta, tb))
            out.first_any.setdefault(pair, float(t))
            level = risk.alarm_level
            out.record(pair, float(t), float(level))
            if level >= alarm:
                out.first_warning.setdefault(pair, float(t))
                self.warn_kind.setdefault(pair, risk.kind)
                out.warnings += 1
                if pair not in out.contacts:
                    out.false_warnings += 1
                    out.false_pairs.add(pair)
                    if min(pair) < 0 and pair not in self.ghosts:
                        at = {int(i): xy for i, xy in zip(t_ids, t_xy, strict=True)}
                        self.ghosts[pair] = [
                            self.ghost_kind(at[i], vi, pose[:, :2], observable, to_truth)
                            for i in risk.ids
                            if i not in to_truth and i in at
                        ]
        return to_truth

    @staticmethod
    def ghost_kind(
        xy: np.ndarray,
        vehicles: np.ndarray,
        vehicles_xy: np.ndarray,
        observable: set[int],
        to_truth: dict[int, int],
    ) -> str:
        """What a track at ``xy`` that the scorer matched to no vehicle was, by the nearest
        true vehicle: ``twin`` (within ``GHOST_M`` of a vehicle another track follows),
        ``off`` (of a vehicle no track follows: dragged off it), ``unseen`` (of a vehicle
        under the scorer's visibility floor), ``phantom`` (no vehicle within ``GHOST_M``: a
        false detection that lasted, or a track that went on without its vehicle)."""
        if not len(vehicles):
            return "phantom"
        d = np.hypot(*(vehicles_xy - xy).T)
        near = int(np.argmin(d))
        if d[near] > GHOST_M:
            return "phantom"
        v = int(vehicles[near])
        if v in to_truth.values():
            return "twin"
        return "off" if v in observable else "unseen"

    @property
    def kind(self) -> str:
        """The scenario's conflict kind (suites made before the kinds: ``scripted``)."""
        return str(self.info.get("conflict", {}).get("kind", "scripted"))

    def _vid(self, i: int) -> str:
        """A truth index's vehicle id; a track matched to no vehicle (negative) as ``track:N``."""
        return self.truth.vehicles[i].vid if i >= 0 else f"track:{-i}"

    def false_cause(self, pair: tuple[int, int]) -> str:
        """Why a falsely warned pair was warned: ``spurious`` (a track of no true vehicle),
        ``near-collision`` (the scenario's own near miss with a true PET under 1 s),
        ``near-miss`` (the scenario's own near miss), ``following`` (warned as rear-end),
        ``background`` (two ordinary drivers, who resolved it themselves)."""
        a, b = pair
        if a < 0 or b < 0:
            return "spurious"
        conflict = self.info.get("conflict", {})
        if {self._vid(a), self._vid(b)} == set(conflict.get("vehicles", [])):
            pet = conflict.get("pet_s")
            return "near-collision" if pet is not None and pet < 1.0 else "near-miss"
        if self.warn_kind.get(pair) == "rear-end":
            return "following"
        return "background"

    def _course(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """True vehicle ``i``'s times (s) and pose rows (x, y, heading, speed)."""
        tr = self.truth
        sel = tr.pose_vehicle == i
        return tr.pose_frame[sel] / tr.fps, tr.pose[sel]

    def true_pet(self, pair: tuple[int, int]) -> float | None:
        """The true post-encroachment time of a pair of true vehicles over the whole
        scenario (:func:`post_encroachment`); None for a spurious track or courses that never
        came within ``PET_M``."""
        if min(pair) < 0:
            return None
        (ta, pa), (tb, pb) = (self._course(i) for i in pair)
        return post_encroachment(ta, pa[:, :2], tb, pb[:, :2], radius=PET_M)

    def true_min_ttc(self, pair: tuple[int, int]) -> float | None:
        """The smallest true constant-velocity time to collision of a pair of true vehicles
        over the scenario (:func:`min_time_to_collision`, centres within
        :func:`contact_radius`); None for a spurious track or a pair never on a collision
        course."""
        if min(pair) < 0:
            return None
        (ta, pa), (tb, pb) = (self._course(i) for i in pair)
        radius = contact_radius(*(self.truth.vehicles[i] for i in pair))
        return min_time_to_collision(ta, pa, tb, pb, radius)

    def vanished_in_view(self, i: int) -> float | None:
        """When true vehicle ``i`` left the twin while a camera saw it (its last pose before
        the scenario's last frame, seen within a frame of it): a vehicle SUMO removed at its
        route's end, which no real road does. None for a vehicle that drove out of view, or
        was there to the end."""
        times, _ = self._course(i)
        fps = self.truth.fps
        if not len(times) or times.max() >= self.truth.pose_frame.max() / fps:
            return None
        end = float(times.max())
        seen = self.last_seen.get(i)
        return end if seen is not None and seen >= end - 1.5 / fps else None

    def offender_brakes(self) -> float | None:
        """When the scenario's scripted offender first braked harder than ``REVEAL_DECEL``
        (its true speed), from ``BRAKE_FROM_S`` before the planned meeting on; None where it
        never did (a near miss by timing alone) or the scenario has no scripted conflict."""
        conflict = self.info.get("conflict") or {}
        index = {v.vid: k for k, v in enumerate(self.truth.vehicles)}
        offender = index.get(conflict.get("offender", ""))
        meeting = conflict.get("planned_meeting_t")
        if offender is None or meeting is None:
            return None
        times, pose = self._course(offender)
        if len(times) < 3:
            return None
        slope = np.gradient(pose[:, 3], times)
        decel = -np.convolve(slope, np.ones(3) / 3, mode="same")
        hard = (times >= float(meeting) - BRAKE_FROM_S) & (decel > REVEAL_DECEL)
        return float(times[np.flatnonzero(hard)[0]]) if hard.any() else None

    def _vanished(self, pair: tuple[int, int], warned: float) -> list[str]:
        """The pair's true vehicles removed in view from ``VANISH_BEFORE_S`` before the
        first warning to ``VANISH_S`` after it."""
        out = []
        for i in pair:
            end = self.vanished_in_view(i) if i >= 0 else None
            if end is not None and warned - VANISH_BEFORE_S <= end <= warned + VANISH_S:
                out.append(self._vid(i))
        return out

    def _false_pair(self, pair: tuple[int, int]) -> dict[str, Any]:
        out = self.outcome
        pet, ttc = self.true_pet(pair), self.true_min_ttc(pair)
        cause = self.false_cause(pair)
        met = pet is not None and (
            pet < CONFLICT_PET_S or (ttc is not None and ttc < CONFLICT_TTC_S)
        )
        scripted = cause in ("near-miss", "near-collision")
        brakes = self.offender_brakes() if scripted else None
        return {
            "ids": [self._vid(pair[0]), self._vid(pair[1])],
            "t": out.first_warning[pair],
            "max_p": out.max_p[pair],
            "kind": self.warn_kind.get(pair, ""),
            "cause": cause,
            # None: the two true courses never came within PET_M of each other.
            "true_pet_s": pet,
            "true_min_ttc_s": ttc,
            # A near collision (the scenario's own pair, its PET under 1 s) is one too.
            "conflict": met or cause == "near-collision",
            # Spurious: what each track of no vehicle was when first warned (GHOST_KINDS).
            "ghosts": self.ghosts.get(pair, []),
            # Its true vehicles that the twin removed in view around the warning.
            "vanished": self._vanished(pair, out.first_warning[pair]),
            # The scenario's own near miss: when its offender began to brake (None: never),
            # and whether the first warning came before that.
            "offender_brakes_t": brakes,
            "before_braking": (
                None if not scripted else brakes is None or out.first_warning[pair] < brakes
            ),
        }

    def report(self) -> dict[str, Any]:
        s = self.scorer.summary()
        out, truth = self.outcome, self.truth
        false_p = [out.max_p[p] for p in out.false_pairs]
        return {
            "id": out.id,
            "label": out.label,
            "kind": self.kind,
            "collisions": [
                {
                    "ids": [truth.vehicles[a].vid, truth.vehicles[b].vid],
                    "t": t,
                    "warned_before": out.warned_before((a, b)) is not None,
                    "lead_s": out.warned_before((a, b)),
                    "lead_any_p_s": out.warned_before((a, b), any_p=True),
                    "max_p": out.max_p.get((a, b), 0.0),
                    # How long before contact both were in view: no method warns earlier.
                    "seen_s": t - max(self.first_seen.get(a, t), self.first_seen.get(b, t)),
                    # ... and both matched by a confirmed track (at most seen_s; 0 where
                    # one was first tracked at or after contact).
                    "tracked_s": max(
                        t - max(self.first_tracked.get(a, t), self.first_tracked.get(b, t)), 0.0
                    ),
                }
                for (a, b), t in sorted(out.contacts.items())
            ],
            "false_warning_pairs": len(out.false_pairs),
            "false_pairs": [
                self._false_pair(q)
                for q in sorted(out.false_pairs, key=lambda q: out.first_warning[q])
            ],
            "false_warnings": out.false_warnings,
            "max_false_p": max(false_p, default=0.0),
            "mota": s["mota"],
            "idf1": s["idf1"],
            "hota": s["hota"],
        }


SWEEP = tuple(round(x, 2) for x in np.arange(0.05, 1.0001, 0.05))
BRIEF = (
    "collision_recall",
    "collision_recall_any_p",
    "false_alarm_rate",
    "false_warning_pairs_per_vehicle_minute",
    "median_lead_s",
    "p10_lead_s",
    "mota",
    "idf1",
    "hota",
    "ms_per_frame",
)


@dataclass
class MethodTotals:
    scorer: TrackingScorer = field(default_factory=lambda: TrackingScorer(max_dist=MATCH_M))
    outcomes: list[CollisionOutcome] = field(default_factory=list)
    kinds: list[str] = field(default_factory=list)  # per outcome
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    per_scenario: list[dict[str, Any]] = field(default_factory=list)

    def absorb(self, run: ScenarioRun) -> None:
        self.scorer.absorb(run.scorer)
        self.outcomes.append(run.outcome)
        self.kinds.append(run.kind)
        for k, v in run.stage_ms.items():
            self.stage_ms.setdefault(k, []).extend(v)
        self.per_scenario.append(run.report())


def by_kind(totals: MethodTotals) -> dict[str, dict[str, float]]:
    """Detection rate, false alarms and lead per conflict kind of the suite's scenarios."""
    out = {}
    for kind in sorted(set(totals.kinds)):
        chosen = [o for o, k in zip(totals.outcomes, totals.kinds, strict=True) if k == kind]
        out[kind] = {"scenarios": float(len(chosen)), **summarise_collisions(chosen)}
    return out


FALSE_CAUSES = ("background", "following", "near-miss", "near-collision", "spurious")


def false_alarm_causes(per_scenario: list[dict[str, Any]]) -> dict[str, float]:
    """Share of safe scenarios with a false warning of each cause (a scenario can count under
    several; ``background`` also split into pairs whose true courses never met, ``apart``,
    and those that did, ``crossed``, and into those where the twin removed one of the two in
    a camera's view around the warning, ``vanished``; ``spurious`` by what the track of no
    vehicle was, :data:`GHOST_KINDS`; the scenario's own near miss, either cause, warned
    before its offender began to brake, ``scripted_before_braking``), the false-alarm rate
    without near collisions (the scenario's own pair with a true PET under 1 s), and without
    any pair that was a serious conflict (``conflict``: courses met, true PET under
    ``CONFLICT_PET_S`` or smallest time to collision under ``CONFLICT_TTC_S``; or a near
    collision). A warning there is defensible; the targets count them all."""
    safe = [s for s in per_scenario if s["label"] == "safe"]
    keys = [
        *(f"false_alarm_{c.replace('-', '_')}" for c in FALSE_CAUSES),
        *(f"false_alarm_spurious_{k}" for k in GHOST_KINDS),
        "false_alarm_background_apart",
        "false_alarm_background_crossed",
        "false_alarm_background_vanished",
        "false_alarm_scripted_before_braking",
        "false_alarm_rate_without_near_collisions",
        "false_alarm_rate_without_conflicts",
    ]
    # Each safe scenario counts once under every key one of its false pairs counts under.
    counts = Counter(
        key for s in safe for key in set().union(*map(_false_pair_keys, s["false_pairs"]))
    )
    return {key: counts[key] / max(len(safe), 1) for key in keys}


def _false_pair_keys(f: dict[str, Any]) -> set[str]:
    """The :func:`false_alarm_causes` keys one false pair counts under."""
    cause = f.get("cause")
    keys = set()
    if cause in FALSE_CAUSES:
        keys.add(f"false_alarm_{cause.replace('-', '_')}")
    if cause == "spurious":
        # Split by what its track of no vehicle was.
        keys |= {f"false_alarm_spurious_{k}" for k in f.get("ghosts", []) if k in GHOST_KINDS}
    if cause == "background":
        # Courses that never met (a route not taken) or that did (one driver gave way).
        keys.add(f"false_alarm_background_{'apart' if f.get('true_pet_s') is None else 'crossed'}")
        if f.get("vanished"):
            # One of the two was removed by the twin in view (a route ending mid-network).
            keys.add("false_alarm_background_vanished")
    if f.get("before_braking"):
        # Warned while the offender still held its crash twin's course.
        keys.add("false_alarm_scripted_before_braking")
    if cause != "near-collision":
        keys.add("false_alarm_rate_without_near_collisions")
    if not f.get("conflict"):
        keys.add("false_alarm_rate_without_conflicts")
    return keys


SEEN_S = 3.0  # collisions whose pair was in view this long before contact


def seen_in_time(per_scenario: list[dict[str, Any]], seen_s: float = SEEN_S) -> dict[str, Any]:
    """Detection rate and median lead over the collisions whose two vehicles were both in a
    camera's view at least ``seen_s`` before contact. A vehicle that comes into view a second
    before it crashes cannot be warned 1.5 s ahead by any method: this says how much of the
    lead the others leave. The targets count every collision. Also: how many collisions had
    both vehicles tracked (a confirmed track matched to each) ``seen_s`` before contact, and
    the median time from both in view to both tracked."""
    cols = [c for s in per_scenario for c in s["collisions"]]
    kept = [c for c in cols if c["seen_s"] >= seen_s]
    leads = [c["lead_s"] for c in kept if c["lead_s"] is not None]
    # From both in view to both tracked: what detection and track confirmation take.
    delays = [c["seen_s"] - c["tracked_s"] for c in cols]
    return {
        "seen_s": seen_s,
        "collisions": len(kept),
        "of": len(cols),
        "tracked": sum(c["tracked_s"] >= seen_s for c in cols),
        "median_track_delay_s": float(np.median(delays)) if delays else None,
        "collision_recall": len(leads) / len(kept) if kept else None,
        "median_lead_s": float(np.median(leads)) if leads else None,
        "p10_lead_s": float(np.percentile(leads, 10)) if leads else None,
    }


def detection_summary(scorer: DetectionScorer) -> dict[str, float]:
    s = scorer.summary(DetectorConfig().score_threshold)
    return {"det_map50": s["map50"], "det_map50_95": s["map50_95"], "det_recall": s["recall"]}
