"""``vtwin demo``: what exists so far, end to end on the SUMO twin, with pictures.

1. Builds (or reuses) our town and a two-scenario suite: one collision, one near miss, with
   four rendered camera videos each (``vtwin twin suite``).
2. Builds (or reuses) the path maps from traversals observed through the cameras (Alg. 1).
3. Runs every frame through the same fusion, tracking, association, prediction and collision
   code the services will run, in this process (the distributed pipeline over Zenoh and the
   ONNX detector replace the in-process loop and the noised truth boxes as they land), printing
   warnings as they happen.
4. Writes per scenario an annotated video — the four cameras with tracks and IDs, predicted
   paths coloured per hypothesis, collision probabilities, and a map — a Fig. 2-style PNG of the
   frames leading to the conflict, and ``summary.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from common.site import SiteConfig
from services.annotate import CameraOverlay, TopDownView, mosaic
from services.evaluate import EvalOptions, ScenarioRun, load_paths
from twin.suite import SuiteOptions, generate_suite
from twin.truth import ScenarioTruth

__all__ = ["run_demo"]

TILE = (640, 360)


def _suite(out: Path, seed: int, quiet: bool) -> Path:
    suite = out / "suite"
    opts = SuiteOptions(
        out=suite,
        scenarios=2,
        seed=seed,
        duration=12.0,
        fps=20.0,
        collision_share=0.5,
        progress=not quiet,
    )
    stamp = suite / "demo-options.json"
    wanted = {"seed": seed, "scenarios": 2, "duration": 12.0, "fps": 20.0}
    if not (
        stamp.exists()
        and json.loads(stamp.read_text()) == wanted
        and (suite / "manifest.json").exists()
    ):
        generate_suite(opts)
        stamp.write_text(json.dumps(wanted))
    return suite


def run_demo(out: Path, seed: int = 7, quiet: bool = False) -> dict[str, Any]:
    """Suite, paths, the per-frame loop, annotated videos and PNGs, ``summary.json``."""
    out.mkdir(parents=True, exist_ok=True)
    suite = _suite(out, seed, quiet)
    site = SiteConfig.load(suite / "site.yaml")
    opts = EvalOptions(suite=suite, progress=not quiet)
    path_map = load_paths(opts)
    manifest = json.loads((suite / "manifest.json").read_text())
    overlays = [CameraOverlay(c.image_to_world(), *c.image_size) for c in site.cameras]
    view = TopDownView(path_map, px_per_m=2.0)
    map_w = int(round(view.width * (2 * TILE[1]) / view.height))

    reports = []
    for info in manifest["scenarios"]:
        sid, label = info["id"], info["label"]
        truth = ScenarioTruth.load(suite / sid / "truth.msgpack")
        run = ScenarioRun(site, path_map, info, truth, opts)
        caps = [cv2.VideoCapture(str(suite / sid / f"{c.id}.mp4")) for c in site.cameras]
        video = out / f"{label}.mp4"
        size = (2 * TILE[0] + map_w, 2 * TILE[1])
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"mp4v"), truth.fps, size)
        frames: list[np.ndarray] = []
        warned: set[tuple[int, int]] = set()
        bar = tqdm(
            total=len(truth.frame_times), desc=f"{label} scenario", disable=quiet, file=sys.stderr
        )
        for fr in run.frames():
            tiles = []
            for cap, ov in zip(caps, overlays, strict=True):
                ok, read = cap.read()
                img = (
                    np.asarray(read, dtype=np.uint8)
                    if ok
                    else np.zeros((ov.height, ov.width, 3), dtype=np.uint8)
                )
                tiles.append(
                    np.asarray(cv2.resize(ov.draw(img, fr.tick, run.alarm_p), TILE), dtype=np.uint8)
                )
            cams = mosaic(tiles, cols=2)
            top = cv2.resize(
                view.draw(fr.tick, run.alarm_p, title=f"{label} {sid}"), (map_w, 2 * TILE[1])
            )
            frame = np.hstack([cams, top])
            writer.write(frame)
            frames.append(frame)
            for risk in fr.tick.risks:
                if risk.p >= run.alarm_p and risk.ids not in warned:
                    warned.add(risk.ids)
                    if not quiet:
                        tqdm.write(
                            f"  WARNING {label} t={fr.t:5.2f}s: tracks {risk.ids[0]} and "
                            f"{risk.ids[1]} p={risk.p:.0%}, meeting in {risk.in_s:.1f}s "
                            f"at ({risk.at[0]:.0f}, {risk.at[1]:.0f})",
                            file=sys.stderr,
                        )
            bar.update()
        bar.close()
        writer.release()
        for cap in caps:
            cap.release()
        # Fig. 2 style: six frames leading up to the (planned) meeting of the scripted pair.
        meet = (
            info["collisions"][0]["t"]
            if info["collisions"]
            else info["conflict"]["planned_meeting_t"]
        )
        key = [meet + d for d in (-3.0, -2.0, -1.5, -1.0, -0.5, 0.0)]
        idx = [int(np.clip(round(t * truth.fps), 0, len(frames) - 1)) for t in key]
        small = [
            np.asarray(cv2.resize(frames[i], (size[0] // 2, size[1] // 2)), dtype=np.uint8)
            for i in idx
        ]
        strip = mosaic(small, 2)
        picture = out / f"{label}.png"
        cv2.imwrite(str(picture), strip)
        rep = run.report()
        rep.update(
            {
                "video": str(video),
                "picture": str(picture),
                "warned_pairs": [list(p) for p in sorted(warned)],
            }
        )
        reports.append(rep)

    summary = {
        "twin": "SUMO town (zones A-D), 4 cameras; boxes: ground truth + 2 px noise (the "
        "detector is not wired in yet); pipeline in process (the Zenoh services are "
        "not wired in yet)",
        "alarm_p": site.thresholds.alarm_p,
        "suite": str(suite),
        "paths": str(suite / "paths.json"),
        "scenarios": reports,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
