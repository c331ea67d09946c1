"""``vtwin paths build``: path maps (Alg. 1) from traversals observed through the cameras.

Each manoeuvre of the site is driven alone several times under varying conditions (speed,
lateral offset within the lane, start time and so sampling phase). Every frame, each camera that
sees the vehicle gives a box (``--from truth``: the ground-truth box plus pixel noise; ``--from
video``: the detector, once it exists), projected to the ground with the camera's homography the
same way the tracker projects detections; boxes of one frame from several cameras are averaged.
The time-ordered ground points of each drive are one traversal for
:func:`vtwin.common.paths.build_path`.

``--from video`` renders every camera's frames of each drive (a different lighting per
traversal) and runs the detector on them; the fused ground points of each frame are matched to
the driven vehicles (Hungarian, within 3 m of where each is, as a person labelling the drives
would), so the positions are the detector's and only the route label comes from the drive.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vtwin.common.geometry import PinholeCamera, box_ground_points, boxes_truncated
from vtwin.common.paths import PathMap, build_path
from vtwin.common.progress import bar_disabled
from vtwin.common.site import SiteConfig
from vtwin.models import model_path
from vtwin.twin.rules import derive_rules
from vtwin.twin.suite import load_world
from vtwin.twin.traffic import TYPE_BY_ID, VehicleSpec, run_sumo
from vtwin.twin.truth import BOX_NOISE_PX, MIN_VISIBLE, SOURCES

__all__ = ["PathBuildOptions", "add_parser", "build_paths", "observe_boxes", "run", "suite_paths"]


@dataclass(frozen=True)
class PathBuildOptions:
    """What ``vtwin paths build`` takes."""

    site: Path
    out: Path
    source: str = "truth"
    traversals: int = 5
    noise_px: float = BOX_NOISE_PX
    min_visible: float = MIN_VISIBLE
    spacing: float = 0.25
    fps: float = 20.0
    seed: int = 0
    progress: bool = True
    model: Path | None = None  # --from video: the ONNX detector (default: ours)
    every: int = 2  # --from video: detect every n-th frame (10 Hz at 20 fps)

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source must be 'truth' or 'video', got {self.source!r}")
        if self.traversals < 1:
            raise ValueError(f"traversals must be >= 1, got {self.traversals!r}")
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every!r}")


_BODY = [(0.0, 1.0, 1.0, 0.0, 1.0)]


def observe_boxes(
    model: PinholeCamera,
    xy: np.ndarray,
    heading: np.ndarray,
    length: float,
    width: float,
    height: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes of one vehicle body over many frames in one camera, without occlusion.

    Returns:
        ``(F, 4)`` boxes in pixels clipped to the image and ``(F,)`` in-image fraction
        (0 where any corner is behind the camera).
    """
    c, s = np.cos(heading), np.sin(heading)
    f = np.stack([c, s], axis=1)
    r = np.stack([s, -c], axis=1)
    corners = []
    for sf, sr in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        base = xy + sf * f * length / 2 + sr * r * width / 2
        for z in (0.0, height):
            corners.append(np.column_stack([base, np.full(len(xy), z)]))
    pts = np.stack(corners, axis=1)  # (F, 8, 3)
    uv, front = model.project(pts.reshape(-1, 3))
    uv = uv.reshape(-1, 8, 2)
    ok = front.reshape(-1, 8).all(axis=1)
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    size = np.array([model.width, model.height], dtype=np.float64)
    clo, chi = np.clip(lo, 0, size), np.clip(hi, 0, size)
    full = np.prod(np.maximum(hi - lo, 1e-9), axis=1)
    inside = np.prod(np.maximum(chi - clo, 0), axis=1)
    frac = np.where(ok, inside / full, 0.0)
    return np.concatenate([clo, chi], axis=1), frac


MATCH_M = 3.0  # --from video: a fused point further than this from every driven car is not one


class _VideoObserver:
    """--from video: renders each camera's frames, detects and fuses them, labels the points."""

    def __init__(self, site: SiteConfig, world: Any, scene: Any, opts: PathBuildOptions) -> None:
        from vtwin.common.detection import Detector, DetectorConfig
        from vtwin.common.pipeline import camera_views
        from vtwin.models import default_model

        # A missing or unusable model: DetectorError (a ValueError) naming the file.
        self.detector = Detector(opts.model or default_model(), DetectorConfig())
        self.views = camera_views(site)
        self.site, self.world, self.scene = site, world, scene
        self.every = opts.every

    def traversals(self, k: int, poses: np.ndarray) -> list[list[np.ndarray]]:
        """Per driven car ``j``: its detected ground points, one per frame it was matched, for
        traversal ``k`` with ``poses`` as :func:`_drives` gives them."""
        from vtwin.common.evaluation import assign_frame
        from vtwin.common.fusion import ground_observations
        from vtwin.twin.render import LIGHTINGS, CameraRenderer

        lighting = sorted(LIGHTINGS)[k % len(LIGHTINGS)]
        cams = self.world.layout.cameras
        renderers = [
            CameraRenderer(c.model, self.scene, LIGHTINGS[lighting], seed=1000 * ci + k)
            for ci, c in enumerate(cams)
        ]
        car = TYPE_BY_ID["car"]
        out: list[list[np.ndarray]] = [[] for _ in range(poses.shape[1])]
        fusion = self.site.thresholds.fusion()
        for f in range(0, len(poses), self.every):
            here = np.flatnonzero(~np.isnan(poses[f, :, 0]))
            rows = [
                (int(j), "car", _colour(int(j)), float(x), float(y), float(h), car.length,
                 car.width, car.height)
                for j, (x, y, h) in zip(here, poses[f, here], strict=True)
            ]  # fmt: skip
            boxes = []
            for r in renderers:
                seen = r.render(rows, draw=False).boxes
                if not len(seen):
                    boxes.append(np.zeros((0, 4)))
                    continue
                d = self.detector(np.asarray(r.render(rows).image, dtype=np.uint8))
                boxes.append(np.asarray(d.boxes, dtype=np.float64))
            pts, _ = ground_observations(self.views, boxes, fusion)
            ri, ci = assign_frame(poses[f, here, :2], pts, MATCH_M)
            for a, b in zip(ri, ci, strict=True):
                out[int(here[a])].append(pts[b])
        return out


def _colour(j: int) -> tuple[int, int, int]:
    """Car ``j``'s body colour (BGR), fixed per manoeuvre."""
    return (60 + 37 * j % 180, 90 + 53 * j % 150, 200 - 29 * j % 160)


def _drives(sim: Any, n_cars: int, offsets: np.ndarray) -> np.ndarray:
    """``(F, n_cars, 3)``: per frame, each driven car's ``x, y`` (car ``j`` drove manoeuvre
    ``j`` as ``p{j}``, moved ``offsets[j]`` to its left) and heading; NaN where not driving."""
    index = {f"p{j}": j for j in range(n_cars)}
    poses = np.full((len(sim.states), n_cars, 3), np.nan)
    for f, st in enumerate(sim.states):
        for row in st:
            j = index.get(sim.vids[int(row[0])])
            if j is not None:
                h = float(row[3])
                poses[f, j, :2] = row[1:3] + offsets[j] * np.array([-np.sin(h), np.cos(h)])
                poses[f, j, 2] = h
    return poses


def build_paths(opts: PathBuildOptions) -> PathMap:
    """Drive, observe and fuse every manoeuvre; writes and returns the path map."""
    site = SiteConfig.load(opts.site)
    suite = opts.site.parent
    if not (suite / "layout.json").is_file():
        raise ValueError(
            f"{opts.site}: `vtwin paths build` drives every route in the twin and needs the "
            f"suite's layout.json beside the site file (a site made by `vtwin twin suite`); for "
            f"a real site, learn the paths from recorded traffic: `vtwin track --site "
            f"{opts.site}`, then `vtwin paths learn --tracks track-out/tracks.csv --out {opts.out}`"
        )
    world, scene = load_world(suite)
    video = _VideoObserver(site, world, scene, opts) if opts.source == "video" else None
    rng = np.random.default_rng(opts.seed)
    man = world.layout.manoeuvres
    cams = world.layout.cameras
    h_inv = {c.id: site.camera(c.id).image_to_world() for c in cams}
    depth = site.thresholds.ground_depth_m
    runs: dict[str, list[np.ndarray]] = {m.id: [] for m in man}
    car = TYPE_BY_ID["car"]
    for k in tqdm(
        range(opts.traversals),
        desc="traversals",
        disable=bar_disabled(opts.progress),
        file=sys.stderr,
    ):
        speeds = rng.uniform(6.0, 13.0, len(man))
        # Manoeuvres sharing an entry edge leave 4 s apart, or SUMO would hold them back.
        rank: dict[str, int] = {}
        starts = np.empty(len(man))
        for j, m in enumerate(man):
            starts[j] = 4.0 * rank.get(m.edges[0], 0) + rng.uniform(0.0, 1.0)
            rank[m.edges[0]] = rank.get(m.edges[0], 0) + 1
        offsets = rng.uniform(-0.3, 0.3, len(man))
        specs = [
            VehicleSpec(f"p{j}", m.edges, float(starts[j]), "car", float(speeds[j]), m.id)
            for j, m in enumerate(man)
        ]
        longest = max(
            float(starts[j]) + float(world.paths[m.id].length) / float(speeds[j])
            for j, m in enumerate(man)
        )
        sim = run_sumo(
            world.net, specs, longest + 3.0, opts.fps, seed=opts.seed + k, collisions=False
        )
        poses = _drives(sim, len(man), offsets)
        if video is not None:
            for j, pts in enumerate(video.traversals(k, poses)):
                if len(pts) >= 2:
                    runs[man[j].id].append(np.array(pts))
            continue
        for j, m in enumerate(man):
            driving = ~np.isnan(poses[:, j, 0])
            if driving.sum() < 2:
                continue
            xy, heading = poses[driving, j, :2], poses[driving, j, 2]
            obs = np.full((len(xy), 2), np.nan)
            count = np.zeros(len(xy))
            for cam in cams:
                boxes, frac = observe_boxes(
                    cam.model, xy, heading, car.length, car.width, car.height
                )
                # The same boxes the runtime fusion keeps (common.fusion.ground_observations).
                seen = (
                    (frac >= opts.min_visible)
                    & ~boxes_truncated(boxes, cam.model.width, cam.model.height)
                    & (boxes[:, 3] - boxes[:, 1] >= site.thresholds.min_box_px)
                )
                if not seen.any():
                    continue
                noisy = boxes[seen] + rng.normal(0, opts.noise_px, (int(seen.sum()), 4))
                g = box_ground_points(noisy, h_inv[cam.id], depth)
                prev = np.nan_to_num(obs[seen]) * count[seen, None]
                count[seen] += 1
                obs[seen] = (prev + g) / count[seen, None]
            keep = count > 0
            if keep.sum() >= 2:
                runs[m.id].append(obs[keep])
    paths = []
    for m in man:
        if runs[m.id]:
            paths.append(build_path(m.id, runs[m.id], spacing=opts.spacing))
    if not paths:
        raise RuntimeError(f"{opts.site}: no manoeuvre was seen by any camera")
    pmap = PathMap(paths, spacing=opts.spacing)
    pmap = pmap.with_rules(derive_rules(world, pmap, opts.traversals))
    pmap.save(opts.out)
    return pmap


def suite_paths(suite: Path, paths: Path | None = None, progress: bool = True) -> PathMap:
    """A twin suite's path map (``paths``, default ``suite/paths.json``); built from truth and
    saved there when missing. A map saved before paths carried rules gets the network's."""
    paths_file = paths or suite / "paths.json"
    if not paths_file.exists():
        build_paths(PathBuildOptions(site=suite / "site.yaml", out=paths_file, progress=progress))
    pmap = PathMap.load(paths_file)
    if not pmap.rules and (suite / "layout.json").exists():
        world, _ = load_world(suite)
        pmap = pmap.with_rules(derive_rules(world, pmap))
    return pmap


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "build", help="drive every route alone, observe it through the cameras, fuse path maps"
    )
    d = PathBuildOptions
    p.add_argument("--site", type=Path, required=True, help="DIR/site.yaml of a twin suite")
    p.add_argument("--out", type=Path, required=True, help="paths file to write")
    p.add_argument(
        "--from",
        dest="source",
        choices=SOURCES,
        default=d.source,
        help="ground-truth boxes with noise, or the detector on rendered video",
    )
    p.add_argument("--traversals", type=int, default=d.traversals, help="drives per route")
    p.add_argument(
        "--model",
        type=model_path,
        default=d.model,
        help="--from video: ONNX detector, a file or a shipped model's name (default: vtwin)",
    )
    p.add_argument(
        "--every", type=int, default=d.every, help="--from video: detect every n-th frame"
    )
    p.add_argument("--noise-px", type=float, default=d.noise_px, help="box noise (truth), pixels")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    opts = PathBuildOptions(
        site=args.site,
        out=args.out,
        source=args.source,
        traversals=args.traversals,
        noise_px=args.noise_px,
        seed=args.seed,
        model=args.model,
        every=args.every,
    )
    pmap = build_paths(opts)
    print(f"wrote {len(pmap)} paths to {args.out}")
    return 0
