"""``vtwin eval --out DIR``: a markdown report with plots and the worst cases as annotated video.

Writes ``REPORT.md``; ``detection_vs_lead.png`` (share of true collisions warned at least L s
before contact, per method); ``detection_vs_false_alarms.png`` (detection rate against the
false-alarm rate as the alarm threshold sweeps 0.05..1); ``latency_per_stage.png`` (p50 and p99
per stage, and each method's time per frame); ``summary.json`` (every method's figures); and for
the headline method the worst missed collision and the worst false alarm, re-run with every
tick kept, as ``worst_missed.mp4``/``.png`` and ``worst_false_alarm.mp4``/``.png``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vtwin.common.jsonio import dumps
from vtwin.common.paths import PathMap
from vtwin.common.site import SiteConfig
from vtwin.harness.annotate import mosaic, render_scenario
from vtwin.harness.observations import ObservationSource, observations
from vtwin.harness.scoring import GHOST_KINDS, ScenarioRun
from vtwin.twin.truth import ScenarioTruth

__all__ = ["TARGETS", "ReportInputs", "worst_cases", "write_report"]

# The floors for the 100-scenario video suite.
TARGETS = {
    "collision_recall": (">=", 0.95),
    "false_alarm_rate": ("<=", 0.05),
    "median_lead_s": (">=", 1.5),
    "idf1": (">=", 0.9),
}
LABELS = {
    "ours": "ours (rules of the road)",
    "kinematic": "kinematic (previous release)",
    "paper": "paper (Alg. 2-5 as written)",
    "ttc": "TTC < 3 s (our tracks)",
    "norfair": "norfair + our prediction",
    "bytetrack": "ByteTrack + our prediction",
    "ocsort": "OC-SORT + our prediction",
}


@dataclass(frozen=True)
class ReportInputs:
    """What a report says of the run besides its figures: where it goes, the command that
    reproduces it, the suite and where the observations came from."""

    out: Path
    command: str
    suite: Path
    observing: ObservationSource


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def worst_cases(summary: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The worst missed collision (lowest peak p among the missed; if none was missed, the
    shortest lead) and the worst false alarm (highest falsely warned p in a safe scenario)."""
    out: dict[str, dict[str, Any]] = {}
    cols = [(sc, c) for sc in summary["per_scenario"] for c in sc["collisions"]]
    missed = [(sc, c) for sc, c in cols if not c["warned_before"]]
    if missed:
        sc, c = min(missed, key=lambda x: x[1]["max_p"])
        out["missed"] = {"scenario": sc["id"], "collision": c, "why": "missed"}
    elif cols:
        sc, c = min(cols, key=lambda x: x[1]["lead_s"])
        out["missed"] = {"scenario": sc["id"], "collision": c, "why": "shortest lead"}
    safe = [sc for sc in summary["per_scenario"] if sc["label"] == "safe" and sc["max_false_p"]]
    if safe:
        sc = max(safe, key=lambda s: (s["max_false_p"], s["false_warnings"]))
        out["false_alarm"] = {"scenario": sc["id"], "max_p": sc["max_false_p"]}
    return out


def _plots(out: Path, summaries: dict[str, dict[str, Any]], alarm: float) -> list[str]:
    try:
        import matplotlib
    except ImportError:
        raise RuntimeError(
            "the report's plots need matplotlib: pip install 'vtwin[report]' (or '.[report]')"
        ) from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    lead_grid = np.linspace(0.0, 3.0, 61)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for m, s in summaries.items():
        leads = np.asarray(s["leads_s"])
        n = max(1.0, s["collisions"])
        ax.plot(lead_grid, [(leads >= x).sum() / n for x in lead_grid], label=LABELS.get(m, m))
    ax.axhline(TARGETS["collision_recall"][1], color="grey", ls=":", lw=1)
    ax.axvline(TARGETS["median_lead_s"][1], color="grey", ls=":", lw=1)
    ax.set(
        xlabel="lead time L (s)",
        ylabel="share of collisions warned >= L before contact",
        title=f"Detection rate vs lead time (p >= {alarm:g})",
        ylim=(0, 1.02),
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "detection_vs_lead.png", dpi=120)
    plt.close(fig)
    files.append("detection_vs_lead.png")

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for m, s in summaries.items():
        rows = s["sweep"]
        fa = [r["false_alarm_rate"] for r in rows]
        rc = [r["collision_recall"] for r in rows]
        (line,) = ax.plot(fa, rc, marker=".", label=LABELS.get(m, m))
        at = min(rows, key=lambda r: abs(r["threshold"] - alarm))
        ax.plot(
            at["false_alarm_rate"], at["collision_recall"], "o", mfc="none", color=line.get_color()
        )
    ax.set(
        xlabel="false-alarm rate (share of safe scenarios with a warning)",
        ylabel="collision detection rate",
        title="Detection vs false alarms, threshold 0.05..1 (circle: alarm_p)",
        xlim=(-0.02, 1.02),
        ylim=(0, 1.02),
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "detection_vs_false_alarms.png", dpi=120)
    plt.close(fig)
    files.append("detection_vs_false_alarms.png")

    first = next(iter(summaries.values()))
    stages = list(first["stage_ms_p50"])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    x = np.arange(len(stages))
    a1.bar(x - 0.2, [first["stage_ms_p50"][k] for k in stages], 0.4, label="p50")
    a1.bar(x + 0.2, [first["stage_ms_p99"][k] for k in stages], 0.4, label="p99")
    a1.set_xticks(x, stages, rotation=30, ha="right", fontsize=8)
    a1.set(ylabel="ms per frame (all cameras)", title=f"Latency per stage ({first['method']})")
    a1.legend()
    names = list(summaries)
    a2.bar(range(len(names)), [summaries[m]["ms_per_frame"] for m in names])
    a2.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    a2.set(ylabel="ms per frame", title="Tracking to collision, per method (mean)")
    fig.tight_layout()
    fig.savefig(out / "latency_per_stage.png", dpi=120)
    plt.close(fig)
    files.append("latency_per_stage.png")
    return files


def _render_case(
    inputs: ReportInputs,
    method: str,
    alarm_p: float,
    site: SiteConfig,
    path_map: PathMap,
    manifest: dict[str, Any],
    sid: str,
    name: str,
    focus_t: float | None,
) -> tuple[str, str] | None:
    """Re-run one scenario with the headline method, keeping every tick; video and a still
    strip. None when the suite has no videos of it."""
    sdir = inputs.suite / sid
    if not all((sdir / f"{c.id}.mp4").is_file() for c in site.cameras):
        return None
    info = next(s for s in manifest["scenarios"] if s["id"] == sid)
    truth = ScenarioTruth.load(sdir / "truth.msgpack")
    src = inputs.observing
    run = ScenarioRun(
        site, path_map, info, truth, alarm_p, method, src.min_visible, keep_ticks=True
    )
    for obs in observations(site, path_map, info, truth, sdir, src):
        run.step(obs)
    n = len(truth.frame_times)
    if focus_t is None:  # the moment of the strongest false warning
        best = max(
            ((t, p) for pair, r in run.outcome.rises.items() if pair not in run.outcome.contacts
             for t, p in r),
            key=lambda x: x[1],
            default=(truth.frame_times[n // 2], 0.0),
        )  # fmt: skip
        focus_t = float(best[0])
    idx = [int(np.clip(round((focus_t + d) * truth.fps), 0, n - 1)) for d in (-2, -1, -0.5, 0)]
    video = inputs.out / f"{name}.mp4"
    stills = render_scenario(
        video, site, path_map, sdir, run.ticks, n, truth.fps, alarm_p, f"{name} {sid}", idx
    )
    small = [
        np.asarray(cv2.resize(f, (f.shape[1] // 2, f.shape[0] // 2)), dtype=np.uint8)
        for f in stills
    ]
    picture = inputs.out / f"{name}.png"
    cv2.imwrite(str(picture), mosaic(small, 2))
    return video.name, picture.name


def write_report(
    inputs: ReportInputs,
    site: SiteConfig,
    path_map: PathMap,
    manifest: dict[str, Any],
    summaries: dict[str, dict[str, Any]],
) -> Path:
    """Write the report into ``inputs.out``; ``summaries``: per method, the headline first.
    Returns the path of REPORT.md."""
    out, src = inputs.out, inputs.observing
    out.mkdir(parents=True, exist_ok=True)
    method = next(iter(summaries))
    first = summaries[method]
    alarm = first["alarm_p"]
    plots = _plots(out, summaries, alarm)
    (out / "summary.json").write_text(dumps(summaries, indent=1))
    n_col = sum(1 for s in manifest["scenarios"][: first["scenarios"]] if s["label"] == "collision")
    lines = [
        f"# vtwin evaluation: {inputs.suite.name}",
        "",
        f"Suite `{inputs.suite}`: {first['scenarios']} scenarios ({n_col} scripted collisions, "
        f"{first['scenarios'] - n_col} safe with near misses), site `{site.site}`, "
        f"{len(site.cameras)} cameras; observations from **{src.source}**"
        + (f" (truth boxes + {src.noise_px:g} px noise)" if src.source == "truth" else "")
        + f"; alarm threshold p >= {alarm:g}. All methods ran on the same observations in the "
        "same run.",
        "",
        "Reproduce:",
        "",
        f"    {inputs.command}",
        "",
        "## Headline and targets",
        "",
        "| metric | target | measured | met |",
        "|---|---|---|---|",
    ]
    for key, (op, goal) in TARGETS.items():
        v = first.get(key)
        ok = v is not None and not math.isnan(v) and (v >= goal if op == ">=" else v <= goal)
        lines.append(f"| {key} | {op} {goal:g} | {_fmt(v)} | {'yes' if ok else 'no'} |")
    lines += [
        f"| collisions scored | | {int(first['collisions'])} | |",
        f"| collision_recall at p > 0 | | {_fmt(first['collision_recall_any_p'])} | |",
        f"| false warning pairs / vehicle-minute | | "
        f"{_fmt(first['false_warning_pairs_per_vehicle_minute'], 3)} | |",
        f"| p10 lead (s) | | {_fmt(first['p10_lead_s'])} | |",
        f"| MOTA / HOTA | | {_fmt(first['mota'])} / {_fmt(first['hota'])} | |",
    ]
    seen = first.get("seen_3s")
    if seen and seen["of"]:
        lines.append(
            f"| of which both in view {seen['seen_s']:g} s before contact: "
            f"{seen['collisions']} of {seen['of']}, detection rate / median lead (s) | | "
            f"{_fmt(seen['collision_recall'])} / {_fmt(seen['median_lead_s'])} | |"
        )
        lines.append(
            f"| both tracked {seen['seen_s']:g} s before contact; median time from both "
            f"in view to both tracked (s) | | {seen['tracked']} of {seen['of']}; "
            f"{_fmt(seen['median_track_delay_s'])} | |"
        )
    causes = first.get("false_alarm_causes")
    if causes:
        lines.append(
            "| false-alarm rate without near collisions / without serious conflicts "
            "(true PET < 1 s or TTC < 2.1 s; docs/risk.md) | | "
            f"{_fmt(causes['false_alarm_rate_without_near_collisions'])} / "
            f"{_fmt(causes['false_alarm_rate_without_conflicts'])} | |"
        )
        ghosts = " / ".join(_fmt(causes[f"false_alarm_spurious_{k}"]) for k in GHOST_KINDS)
        lines.append(
            "| false-alarm rate by cause: background / following / near miss / spurious "
            f"({', '.join(GHOST_KINDS)}) | | {_fmt(causes['false_alarm_background'])} / "
            f"{_fmt(causes['false_alarm_following'])} / {_fmt(causes['false_alarm_near_miss'])} "
            f"/ {_fmt(causes['false_alarm_spurious'])} ({ghosts}) | |"
        )
        lines.append(
            "| background false alarms with a vehicle the twin removed in a camera's view "
            f"(a route ending mid-network) | | {_fmt(causes['false_alarm_background_vanished'])} "
            "| |"
        )
        lines.append(
            "| the scenario's own near miss warned before its offender began to brake (no "
            "method tells it from its crash twin before that) | | "
            f"{_fmt(causes.get('false_alarm_scripted_before_braking'))} | |"
        )
    if "det_map50" in first:
        lines.append(
            f"| detection mAP@0.5 / recall | | {_fmt(first['det_map50'], 3)} / "
            f"{_fmt(first['det_recall'], 3)} | |"
        )
    lines += [
        "",
        "## Methods (same observations, same run)",
        "",
        "| method | detection rate | at p > 0 | false-alarm rate | false pairs / veh-min "
        "| median lead (s) | p10 lead (s) | IDF1 | MOTA | ms / frame |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m, s in summaries.items():
        lines.append(
            f"| {LABELS.get(m, m)} | {_fmt(s['collision_recall'])} | "
            f"{_fmt(s['collision_recall_any_p'])} | {_fmt(s['false_alarm_rate'])} | "
            f"{_fmt(s['false_warning_pairs_per_vehicle_minute'], 3)} | "
            f"{_fmt(s['median_lead_s'])} | {_fmt(s['p10_lead_s'])} | {_fmt(s['idf1'])} | "
            f"{_fmt(s['mota'])} | {_fmt(s['ms_per_frame'], 1)} |"
        )
    lines += [
        "",
        "ms / frame: tracking to collision test on one core, per frame of all cameras, "
        "excluding the shared detection and fusion.",
        "",
        "## Plots",
        "",
    ]
    lines += [f"![{p}]({p})" for p in plots]
    lines += ["", "## Latency per stage (headline method)", "", "| stage | p50 ms | p99 ms |"]
    lines += ["|---|---|---|"]
    for k, v in first["stage_ms_p50"].items():
        lines.append(f"| {k} | {_fmt(v)} | {_fmt(first['stage_ms_p99'][k])} |")
    if src.det_cache is not None and src.source == "video":
        lines += [
            "",
            f"Detection times are those measured when the `--det-cache` entries "
            f"(`{src.det_cache}`) were made, not in this run.",
        ]
    lines += ["", "## Worst cases (headline method)", ""]
    cases = worst_cases(first)
    if "missed" in cases:
        c = cases["missed"]
        col = c["collision"]
        got = _render_case(
            inputs, method, alarm, site, path_map, manifest, c["scenario"], "worst_missed", col["t"]
        )
        lines.append(
            f"- Worst {'missed collision' if c['why'] == 'missed' else 'collision (shortest lead)'}"
            f": scenario `{c['scenario']}`, vehicles {' and '.join(col['ids'])}, contact at "
            f"{col['t']:.2f} s, peak p {col['max_p']:.2f}, lead {_fmt(col['lead_s'])} s."
        )
        if got:
            lines.append(f"  Video: [{got[0]}]({got[0]}); frames 2, 1, 0.5 s before contact "
                         f"and at contact:\n\n  ![{got[1]}]({got[1]})")  # fmt: skip
    else:
        lines.append("- No collision in this suite.")
    if "false_alarm" in cases:
        c = cases["false_alarm"]
        got = _render_case(
            inputs,
            method,
            alarm,
            site,
            path_map,
            manifest,
            c["scenario"],
            "worst_false_alarm",
            None,
        )
        lines.append(
            f"- Worst false alarm: safe scenario `{c['scenario']}`, a pair warned with p "
            f"{c['max_p']:.2f}."
        )
        if got:
            lines.append(f"  Video: [{got[0]}]({got[0]}); frames up to the strongest warning:"
                         f"\n\n  ![{got[1]}]({got[1]})")  # fmt: skip
    else:
        lines.append("- No false alarm in the safe scenarios.")
    lines += [
        "",
        "## Per scenario (headline method)",
        "",
        "| scenario | label | collisions warned before contact | lead (s) | false pairs | IDF1 |",
        "|---|---|---|---|---|---|",
    ]
    for sc in first["per_scenario"]:
        warned = sum(c["warned_before"] for c in sc["collisions"])
        leads = ", ".join(_fmt(c["lead_s"]) for c in sc["collisions"]) or "-"
        lines.append(
            f"| {sc['id']} | {sc['label']} | {warned}/{len(sc['collisions'])} | {leads} | "
            f"{sc['false_warning_pairs']} | {_fmt(sc['idf1'])} |"
        )
    report = out / "REPORT.md"
    report.write_text("\n".join(lines) + "\n")
    return report
