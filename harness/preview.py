"""``vtwin twin preview``: every camera's view of one frame, with truth boxes, paths, collisions."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from vtwin.common.paths import PathMap
from vtwin.harness.annotate import mosaic
from vtwin.twin.render import LIGHTINGS, CameraRenderer, Image
from vtwin.twin.suite import load_world, renderer_seed
from vtwin.twin.truth import ScenarioTruth

__all__ = ["add_parser", "draw_polyline_3d", "preview", "run"]

PATH_COLOURS = [(255, 180, 0), (0, 200, 255), (255, 0, 200), (0, 255, 120), (120, 120, 255)]


def draw_polyline_3d(
    img: Image, r: CameraRenderer, pts: np.ndarray, colour: tuple[int, ...], thickness: int = 1
) -> None:
    """Draw a ground polyline ``(N, 2)`` metres, dropping points behind the camera."""
    cam = r.to_cam(np.column_stack([pts, np.zeros(len(pts))]))
    ok = cam[:, 2] > 1.0
    if ok.sum() < 2:
        return
    uv = cam[ok] @ r.camera.intrinsics().T
    uv = uv[:, :2] / uv[:, 2:3]
    if np.abs(uv).max() > 1e6:
        uv = np.clip(uv, -1e5, 1e5)
    cv2.polylines(img, [np.round(uv).astype(np.int32)], False, colour, thickness, cv2.LINE_AA)


def preview(suite: Path, scenario: str | None, out: Path, frame: int | None = None) -> Path:
    """Write a mosaic of all cameras at one frame of one scenario (default: the first
    collision of the first collision scenario, else the middle frame)."""
    manifest = json.loads((suite / "manifest.json").read_text())
    scenarios = {s["id"]: s for s in manifest["scenarios"]}
    if scenario is None:
        with_col = [s for s in manifest["scenarios"] if s["collisions"]]
        scenario = (with_col or manifest["scenarios"])[0]["id"]
    if scenario not in scenarios:
        raise ValueError(f"{suite}: no scenario {scenario!r} (have {', '.join(scenarios)})")
    info = scenarios[scenario]
    truth = ScenarioTruth.load(suite / scenario / "truth.msgpack")
    if frame is None:
        frame = (
            int(np.searchsorted(truth.frame_times, info["collisions"][0]["t"]))
            if info["collisions"]
            else len(truth.frame_times) // 2
        )
    frame = int(np.clip(frame, 0, len(truth.frame_times) - 1))
    world, scene = load_world(suite)
    paths_file = suite / "paths.json"
    path_lines = (
        [p.points for p in PathMap.load(paths_file).paths]
        if paths_file.exists()
        else [p.points for p in world.paths.values()]
    )
    tiles = []
    rows = truth.render_rows(frame)
    for ci, cam in enumerate(world.layout.cameras):
        lighting = info.get("lighting", "day")
        r = CameraRenderer(cam.model, scene, LIGHTINGS[lighting], seed=renderer_seed(ci, lighting))
        img = r.render(rows).image
        for k, line in enumerate(path_lines):
            draw_polyline_3d(img, r, line, PATH_COLOURS[k % len(PATH_COLOURS)])
        bv, boxes = truth.boxes(frame, ci)
        for v, b in zip(bv, boxes, strict=True):
            colour = (0, 255, 0) if b[4] >= 0.3 else (0, 200, 255)
            cv2.rectangle(img, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])), colour, 2)
            cv2.putText(
                img,
                f"{truth.vehicles[int(v)].vid} {b[4]:.0%}",
                (int(b[0]), max(12, int(b[1]) - 4)),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45,
                colour,
                1,
                cv2.LINE_AA,
            )
        for c in info["collisions"]:
            cc = r.to_cam(np.array([[c["at"][0], c["at"][1], 0.0]]))
            if cc[0, 2] > 1.0:
                uv = (cc @ r.camera.intrinsics().T)[0]
                p = (int(uv[0] / uv[2]), int(uv[1] / uv[2]))
                cv2.drawMarker(img, p, (0, 0, 255), cv2.MARKER_TILTED_CROSS, 28, 3)
                cv2.putText(
                    img,
                    f"collision {c['ids'][0]}-{c['ids'][1]} t={c['t']:.2f}s",
                    (p[0] + 12, p[1]),
                    cv2.FONT_HERSHEY_SIMPLEX,
                    0.6,
                    (0, 0, 255),
                    2,
                )
        cv2.putText(
            img,
            f"{cam.id} (zone {cam.zone})  {scenario} {info['label']} "
            f"t={truth.frame_times[frame]:.2f}s",
            (10, 28),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.8,
            (255, 255, 255),
            2,
            cv2.LINE_AA,
        )
        tiles.append(img)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), mosaic(tiles, cols=2 if len(tiles) > 1 else 1))
    return out


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("preview", help="a PNG mosaic of all cameras at one frame")
    p.add_argument("dir", type=Path, help="suite folder")
    p.add_argument("--scenario", default=None, help="scenario id (default: first collision)")
    p.add_argument("--frame", type=int, default=None, help="frame index (default: contact)")
    p.add_argument("--out", type=Path, required=True, help="PNG file to write")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print(f"wrote {preview(args.dir, args.scenario, args.out, args.frame)}")
    return 0
