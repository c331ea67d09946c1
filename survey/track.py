"""``vtwin track``: a site's recorded videos through detection and the fusion tracker, offline.

For a site without a path map yet (a real camera just calibrated) or to look at what the
pipeline makes of a recording: every camera's video (its ``source`` in the site file, or
``--source CAM=FILE``) is read frame by frame, detected with the camera's model, fused on the
ground plane and tracked, as the services do but in one process, with no bus. Writes

- ``tracks.csv``: one row per confirmed track and frame (site metres; UTM or latitude and
  longitude too when the site has a ``ground`` frame), the input of ``vtwin paths learn``;
- ``<camera>.mp4``: each camera's video with the detections, the tracks' ground points and ids
  and their trails;
- ``tracks.png``: the last frame of the first camera with every track's whole trail.

With a path map beside the site the forecast runs too; without one, tracks only.
``--compare FILE.gpkg`` compares the tracks with OpenTrafficCam's ground-plane tracks of the
same video (see :mod:`vtwin.survey.peer`).
"""

from __future__ import annotations

import argparse
import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vtwin.common.detection import Detector, DetectorConfig
from vtwin.common.jsonio import dumps
from vtwin.common.messages import DetectionsMessage
from vtwin.common.paths import PathMap
from vtwin.common.pipeline import FusionStage
from vtwin.common.progress import bar_disabled
from vtwin.common.site import SiteConfig
from vtwin.harness.annotate import outlined_text
from vtwin.services.detector import camera_model, camera_source

__all__ = ["TrackOptions", "TrackRow", "add_parser", "run", "run_track", "to_world"]

# BGR, one per track id.
_PALETTE = [(255, 160, 0), (0, 200, 0), (200, 0, 200), (0, 200, 255), (255, 255, 0), (80, 80, 255)]


@dataclass(frozen=True)
class TrackOptions:
    site: Path
    out: Path
    sources: dict[str, str] = field(default_factory=dict)  # camera -> file, overriding the site
    model: Path | None = None
    score: float = DetectorConfig.score_threshold
    max_frames: int | None = None
    compare: Path | None = None
    video: bool = True
    progress: bool = True


@dataclass(frozen=True)
class TrackRow:
    """One confirmed track at one frame."""

    frame: int
    t: float
    track: int
    x: float
    y: float
    speed: float
    heading: float
    cams: tuple[str, ...]


def to_world(site: SiteConfig, xy: np.ndarray) -> tuple[tuple[str, str], np.ndarray] | None:
    """Site metres ``(N, 2)`` in the site's ground frame (UTM or latitude/longitude); None when
    the site has no ground frame."""
    g = site.ground
    if g is None or g.kind == "local":
        return None
    names = ("easting", "northing") if g.kind == "utm" else ("lat", "lon")
    return names, g.frame().from_local(xy)


def run_track(opts: TrackOptions) -> dict[str, Any]:
    """Track every frame; write the outputs; returns a summary (and the comparison)."""
    from vtwin.harness.annotate import CameraOverlay
    from vtwin.services.detector import _open_source  # the detector's own checks of a source

    site = SiteConfig.load(opts.site)
    unknown = sorted(set(opts.sources) - {c.id for c in site.cameras})
    if unknown:
        raise ValueError(f"--source for camera(s) the site does not have: {', '.join(unknown)}")
    path_map = PathMap.load(site.paths_file) if site.paths_file.is_file() else PathMap([])
    caps: dict[str, cv2.VideoCapture] = {}
    dets: dict[str, Detector] = {}
    fps = 0.0
    for cam in site.cameras:
        src = opts.sources.get(cam.id) or camera_source(site, cam.id, None)
        cap, is_file = _open_source(src)
        if cap is None or not is_file:
            raise ValueError(f"camera {cam.id}: {src} is live; vtwin track reads recorded files")
        caps[cam.id] = cap
        fps = fps or float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        dets[cam.id] = Detector(
            camera_model(site, cam.id, opts.model), DetectorConfig(score_threshold=opts.score)
        )
    fps = fps or 10.0
    n_frames = int(min(c.get(cv2.CAP_PROP_FRAME_COUNT) or 0 for c in caps.values())) or None
    fusion = FusionStage(site, path_map)
    overlays = {c.id: CameraOverlay(c.image_to_world(), *c.image_size) for c in site.cameras}
    opts.out.mkdir(parents=True, exist_ok=True)
    writers: dict[str, cv2.VideoWriter] = {}
    rows: list[TrackRow] = []
    trails: dict[int, list[np.ndarray]] = {}
    last: dict[str, np.ndarray] = {}
    boxes_seen = 0
    total = min(n_frames or 10**9, opts.max_frames or 10**9)
    bar = _progress(total if total < 10**9 else None, opts.progress)
    k = 0
    try:
        while opts.max_frames is None or k < opts.max_frames:
            frames: dict[str, NDArray[np.uint8]] = {}
            for cid, cap in caps.items():
                ok, grabbed = cap.read()
                if ok:
                    frames[cid] = np.asarray(grabbed, dtype=np.uint8)
            if not frames:
                break
            t = k / fps
            msgs = {}
            for cid, img in frames.items():
                d = dets[cid](img)
                h, w = img.shape[:2]
                boxes_seen += len(d)
                msgs[cid] = DetectionsMessage(
                    cam=cid,
                    seq=k,
                    t=t,
                    size=(w, h),
                    boxes=d.rows(),
                    classes=d.class_names(),
                )
            tracks, tick = fusion.step(t, msgs)
            for tr in tracks.tracks:
                rows.append(
                    TrackRow(k, t, tr.id, tr.xy[0], tr.xy[1], tr.speed, tr.heading, tr.cams)
                )
                trails.setdefault(tr.id, []).append(np.asarray(tr.xy))
            if opts.video:
                for cid, img in frames.items():
                    pic = _annotate(img, msgs[cid], overlays[cid], tick, trails)
                    if cid not in writers:
                        h, w = pic.shape[:2]
                        writers[cid] = cv2.VideoWriter(
                            str(opts.out / f"{cid}.mp4"),
                            cv2.VideoWriter.fourcc(*"mp4v"),
                            fps,
                            (w, h),
                        )
                    writers[cid].write(pic)
                    last[cid] = img
            k += 1
            bar.update(1)
    finally:
        bar.close()
        for cap in caps.values():
            cap.release()
        for wr in writers.values():
            wr.release()
    _write_csv(opts.out / "tracks.csv", site, rows)
    summary: dict[str, Any] = {
        "site": site.site,
        "frames": k,
        "fps": fps,
        "cameras": len(caps),
        "boxes_per_frame": round(boxes_seen / max(k, 1) / max(len(caps), 1), 2),
        "tracks": len({r.track for r in rows}),
        "tracks_csv": str(opts.out / "tracks.csv"),
    }
    first = site.cameras[0].id
    if opts.video and first in last:
        png = opts.out / "tracks.png"
        cv2.imwrite(str(png), _trail_picture(last[first], overlays[first], trails))
        summary["picture"] = str(png)
    if opts.compare is not None:
        from vtwin.survey.peer import compare_tracks, read_otvision_tracks

        summary["compare"] = {
            "their_ground_points": compare_tracks(rows, read_otvision_tracks(opts.compare, site)),
            # Their boxes placed on the ground as ours are: what differs is the tracking.
            "their_boxes_our_rule": compare_tracks(
                rows, read_otvision_tracks(opts.compare, site, site.cameras[0].id)
            ),
        }
    return summary


def _progress(total: int | None, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc="vtwin track", unit="frame", disable=bar_disabled(enabled))


def _colour(track: int) -> tuple[int, int, int]:
    return _PALETTE[track % len(_PALETTE)]


def _annotate(
    img: np.ndarray,
    msg: DetectionsMessage,
    overlay: Any,
    tick: Any,
    trails: dict[int, list[np.ndarray]],
) -> np.ndarray:
    out = img.copy()
    for b in msg.boxes:
        cv2.rectangle(out, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])), (200, 200, 200), 1)
    live = {int(i) for i in tick.tracks.ids[tick.tracks.confirmed]}
    for tid, pts in trails.items():
        if tid in live and len(pts) >= 2:
            uv, ok = overlay._project(np.asarray(pts))
            if ok.all():
                cv2.polylines(out, [uv], False, _colour(tid), 2, cv2.LINE_AA)
    overlay.draw(out, tick)
    _legend(out, ["grey box: detection", "dot + id: track on the ground", "line: its trail"])
    return out


def _trail_picture(
    img: np.ndarray, overlay: Any, trails: dict[int, list[np.ndarray]]
) -> np.ndarray:
    out = img.copy()
    for tid, pts in trails.items():
        uv, ok = overlay._project(np.asarray(pts))
        if len(pts) < 2 or not ok.all():
            continue
        cv2.polylines(out, [uv], False, _colour(tid), 3, cv2.LINE_AA)
        cv2.circle(out, tuple(int(v) for v in uv[-1]), 6, _colour(tid), -1, cv2.LINE_AA)
        outlined_text(out, str(tid), (int(uv[-1][0]) + 8, int(uv[-1][1]) - 8), _colour(tid), 0.55)
    _legend(out, [f"{len(trails)} tracks: ground trail and last position, by id"])
    return out


def _legend(img: np.ndarray, lines: list[str]) -> None:
    cv2.rectangle(
        img, (4, img.shape[0] - 10 - 20 * len(lines)), (330, img.shape[0] - 4), (40, 40, 40), -1
    )
    for k, line in enumerate(lines):
        outlined_text(img, line, (10, img.shape[0] - 12 - 20 * (len(lines) - 1 - k)), scale=0.55)


def _write_csv(file: Path, site: SiteConfig, rows: list[TrackRow]) -> None:
    xy = np.array([[r.x, r.y] for r in rows], dtype=np.float64).reshape(-1, 2)
    world = to_world(site, xy)
    with file.open("w", newline="") as fh:
        w = csv.writer(fh)
        head = ["frame", "t", "track", "x", "y", "speed", "heading", "cams"]
        w.writerow(head + (list(world[0]) if world else []))
        for k, r in enumerate(rows):
            extra = (
                [f"{v:.3f}" if world[0][0] == "easting" else f"{v:.8f}" for v in world[1][k]]
                if world
                else []
            )
            w.writerow(
                [
                    r.frame,
                    f"{r.t:.3f}",
                    r.track,
                    f"{r.x:.3f}",
                    f"{r.y:.3f}",
                    f"{r.speed:.3f}",
                    f"{r.heading:.4f}",
                    "+".join(r.cams),
                    *extra,
                ]
            )


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "track",
        help="a site's recorded videos through detection and tracking, offline: tracks.csv, "
        "annotated videos",
        description=__doc__,
    )
    p.add_argument("--site", type=Path, required=True, help="site file")
    p.add_argument(
        "--out", type=Path, default=Path("track-out"), help="output folder (%(default)s)"
    )
    p.add_argument(
        "--source",
        action="append",
        default=[],
        metavar="CAM=FILE",
        help="a camera's video instead of its source in the site file (repeat)",
    )
    p.add_argument(
        "--model",
        type=Path,
        help="ONNX detect model for every camera "
        "(default: each camera's model in the site file, else ours)",
    )
    p.add_argument(
        "--score",
        type=float,
        default=TrackOptions.score,
        help="detection score threshold (%(default)s)",
    )
    p.add_argument("--max-frames", type=int, help="stop after this many frames")
    p.add_argument("--compare", type=Path, help="OpenTrafficCam .gpkg tracks of the same video")
    p.add_argument("--no-video", action="store_true", help="write tracks.csv only")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    sources = {}
    for item in args.source:
        cam, sep, file = item.partition("=")
        if not sep or not cam or not file:
            raise ValueError(f"--source {item!r}: expected CAM=FILE")
        sources[cam] = file
    opts = TrackOptions(
        site=args.site,
        out=args.out,
        sources=sources,
        model=args.model,
        score=args.score,
        max_frames=args.max_frames,
        compare=args.compare,
        video=not args.no_video,
    )
    summary = run_track(opts)
    if args.json:
        print(dumps(summary))
    else:
        print(
            f"vtwin track: {summary['frames']} frames of {summary['cameras']} camera(s), "
            f"{summary['boxes_per_frame']} boxes a frame a camera, {summary['tracks']} tracks "
            f"-> {summary['tracks_csv']}"
        )
        if "compare" in summary:
            print("compared with the other system's tracks: " + dumps(summary["compare"]))
    return 0
