"""``vtwin demo``: what exists so far, end to end, with pictures.

For now the demo runs on the analytic crossroads twin (:mod:`twin.synthetic`) in one process:
path maps built from noisy traversals (Alg. 1), then a collision scenario and a safe near-miss
scenario through tracking, association, prediction and collision assessment, with live warnings,
an annotated video and a Fig. 2-style PNG per scenario, and ``summary.json``. The SUMO twin,
the detector and the distributed pipeline replace the pieces as they land.
"""

from __future__ import annotations

import json
import logging
import sys
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from common.paths import PathMap, build_path
from common.pipeline import SitePipeline, TickResult
from common.site import Thresholds
from services.annotate import TopDownView, mosaic
from twin.synthetic import (
    Frame,
    ScriptedVehicle,
    closest_approach,
    crossroads,
    simulate,
    traversals,
)

logger = logging.getLogger(__name__)

CONTACT_M = 2.0  # centre distance at which two synthetic vehicles touch


@dataclass(frozen=True)
class ScenarioSummary:
    """What happened in one scenario and whether we warned in time."""

    id: str
    label: str
    true_collisions: list[dict[str, Any]]
    warnings: list[dict[str, Any]]
    false_alarm_pairs: list[list[int]]
    video: str
    picture: str


def _scenario(kind: str, routes: dict[str, Any]) -> list[ScriptedVehicle]:
    """Straight-through from the south meets a left turn from the north (the paper's case)."""
    a, b = routes["S_straight"], routes["N_left"]
    sa, sb, _ = closest_approach(a, b)
    va, vb, meet = 10.0, 8.0, 7.0
    late = 0.0 if kind == "collision" else 2.5  # safe: the turner arrives 2.5 s after
    return [
        ScriptedVehicle(1, "S_straight", meet - sa / va, va),
        ScriptedVehicle(2, "N_left", meet + late - sb / vb, vb),
        # Background traffic that crosses the junction well apart in time.
        ScriptedVehicle(3, "E_straight", 0.0, 11.0),
        ScriptedVehicle(4, "W_right", 1.0, 7.0),
        ScriptedVehicle(5, "S_straight", meet - sa / va - 3.0, 10.0),
    ]


def _true_contacts(
    frames: list[Frame], vehicles: list[ScriptedVehicle], fps: float, routes: dict[str, Any]
) -> dict[tuple[int, int], float]:
    """First time each pair of scripted vehicles comes within CONTACT_M."""
    out: dict[tuple[int, int], float] = {}
    for f in frames:
        pos = {}
        for v in vehicles:
            s = v.s0 + v.speed * (f.t - v.t0)
            r = routes[v.route]
            if f.t >= v.t0 and s <= r.length:
                pos[v.vid] = r.at(s)
        ids = sorted(pos)
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                if (a, b) not in out and np.hypot(*(pos[a] - pos[b])) < CONTACT_M:
                    out[(a, b)] = f.t
    return out


def run_demo(out: Path, seed: int = 7, fps: float = 20.0, quiet: bool = False) -> dict[str, Any]:
    """Build paths, run both scenarios, write pictures and ``summary.json`` under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    truth_routes = crossroads()
    routes = {r.id: r for r in truth_routes}
    thr = Thresholds()

    built = []
    for r in tqdm(truth_routes, desc="path maps (Alg. 1)", disable=quiet, file=sys.stderr):
        built.append(build_path(r.id, traversals(r, 5, rng)))
    path_map = PathMap(built)
    path_map.save(out / "paths.json")
    view = TopDownView(path_map, px_per_m=5.0)

    summaries = []
    for kind in ("collision", "safe"):
        vehicles = _scenario(kind, routes)
        frames = simulate(
            truth_routes, vehicles, 10.0, fps, rng, noise_m=0.15, miss_rate=0.05, false_rate=0.05
        )
        contacts = _true_contacts(frames, vehicles, fps, routes)
        pipe = SitePipeline(path_map, thr.tracker(), thr.prediction(), thr.collision())
        votes: dict[int, Counter[int]] = {}
        first_warn: dict[tuple[int, int], dict[str, Any]] = {}
        video_path = out / f"{kind}.mp4"
        writer = cv2.VideoWriter(
            str(video_path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (view.width, view.height)
        )
        ticks: list[TickResult] = []
        for f in tqdm(frames, desc=f"scenario {kind}", disable=quiet, file=sys.stderr):
            tick = pipe.step(f.t, f.centroids)
            ticks.append(tick)
            for k, det in enumerate(tick.tracks.det):
                if det >= 0 and f.truth[det] >= 0:
                    votes.setdefault(int(tick.tracks.ids[k]), Counter())[int(f.truth[det])] += 1
            for risk in tick.risks:
                if risk.p < thr.alarm_p:
                    continue
                ta = votes.get(risk.ids[0], Counter()).most_common(1)
                tb = votes.get(risk.ids[1], Counter()).most_common(1)
                ga, gb = (ta[0][0] if ta else -1), (tb[0][0] if tb else -1)
                pair = (min(ga, gb), max(ga, gb))
                if pair not in first_warn:
                    first_warn[pair] = {
                        "t": f.t,
                        "tracks": list(risk.ids),
                        "p": risk.p,
                        "in_s": risk.in_s,
                        "at": list(risk.at),
                    }
                    if not quiet:
                        tqdm.write(
                            f"  WARNING {kind} t={f.t:5.2f}s tracks {risk.ids[0]}-"
                            f"{risk.ids[1]} p={risk.p:.0%} meeting in {risk.in_s:.1f}s",
                            file=sys.stderr,
                        )
            writer.write(view.draw(tick, thr.alarm_p, title=kind))
        writer.release()

        # A Fig. 2-style strip: frames leading up to the (intended) meeting.
        key_t = [4.5, 5.5, 6.0, 6.5, 7.0, 7.5]
        pics = [
            view.draw(ticks[min(int(t * fps), len(ticks) - 1)], thr.alarm_p, title=kind)
            for t in key_t
        ]
        pic_path = out / f"{kind}.png"
        cv2.imwrite(str(pic_path), mosaic(pics, cols=3))

        true = []
        for pair, t_contact in sorted(contacts.items()):
            w = first_warn.get(pair)
            warned = w is not None and w["t"] < t_contact
            true.append(
                {
                    "ids": list(pair),
                    "contact_t": t_contact,
                    "warned_before": warned,
                    "lead_s": (t_contact - w["t"]) if warned and w else None,
                }
            )
        false_pairs = [list(p) for p in first_warn if p not in contacts]
        summaries.append(
            ScenarioSummary(
                id=kind,
                label=kind,
                true_collisions=true,
                warnings=[{"truth_ids": list(p), **w} for p, w in first_warn.items()],
                false_alarm_pairs=false_pairs,
                video=str(video_path),
                picture=str(pic_path),
            )
        )

    summary = {
        "twin": "analytic crossroads (twin.synthetic); the SUMO twin is not wired in yet",
        "alarm_p": thr.alarm_p,
        "paths": str(out / "paths.json"),
        "scenarios": [asdict(s) for s in summaries],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
