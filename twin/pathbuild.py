"""``vtwin paths build``: path maps (Alg. 1) from traversals observed through the cameras.

Each manoeuvre of the site is driven alone several times under varying conditions (speed,
lateral offset within the lane, start time and so sampling phase). Every frame, each camera that
sees the vehicle gives a box (``--from truth``: the ground-truth box plus pixel noise; ``--from
video``: the detector, once it exists), projected to the ground with the camera's homography the
same way the tracker projects detections; boxes of one frame from several cameras are averaged.
The time-ordered ground points of each drive are one traversal for
:func:`common.paths.build_path`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.geometry import PinholeCamera, box_ground_points, boxes_truncated
from common.paths import PathMap, build_path
from common.site import SiteConfig
from twin.suite import load_world
from twin.traffic import TYPE_BY_ID, VehicleSpec, run_sumo

__all__ = ["PathBuildOptions", "build_paths", "observe_boxes"]


@dataclass(frozen=True)
class PathBuildOptions:
    """What ``vtwin paths build`` takes."""

    site: Path
    out: Path
    source: str = "truth"
    traversals: int = 5
    noise_px: float = 2.0
    min_visible: float = 0.3
    spacing: float = 0.25
    fps: float = 20.0
    seed: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        if self.source not in ("truth", "video"):
            raise ValueError(f"source must be 'truth' or 'video', got {self.source!r}")
        if self.traversals < 1:
            raise ValueError(f"traversals must be >= 1, got {self.traversals!r}")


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


def build_paths(opts: PathBuildOptions) -> PathMap:
    """Drive, observe and fuse every manoeuvre; writes and returns the path map."""
    if opts.source == "video":
        raise NotImplementedError(
            "paths from detector output on rendered traversals is not implemented yet; "
            "use --from truth"
        )
    site = SiteConfig.load(opts.site)
    suite = opts.site.parent
    world, _ = load_world(suite)
    rng = np.random.default_rng(opts.seed)
    man = world.layout.manoeuvres
    cams = world.layout.cameras
    h_inv = {c.id: site.camera(c.id).image_to_world() for c in cams}
    depth = site.thresholds.ground_depth_m
    runs: dict[str, list[np.ndarray]] = {m.id: [] for m in man}
    car = TYPE_BY_ID["car"]
    for k in tqdm(
        range(opts.traversals), desc="traversals", disable=not opts.progress, file=sys.stderr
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
        for j, m in enumerate(man):
            vid = f"p{j}"
            if vid not in sim.vids:
                continue
            vi = sim.vids.index(vid)
            rows = [
                (t, st[st[:, 0] == vi][0])
                for t, st in zip(sim.times, sim.states, strict=True)
                if np.any(st[:, 0] == vi)
            ]
            if len(rows) < 2:
                continue
            t = np.array([r[0] for r in rows])
            pose = np.array([r[1] for r in rows])
            normal = np.stack([-np.sin(pose[:, 3]), np.cos(pose[:, 3])], axis=1)
            xy = pose[:, 1:3] + offsets[j] * normal
            obs = np.full((len(t), 2), np.nan)
            count = np.zeros(len(t))
            for cam in cams:
                boxes, frac = observe_boxes(
                    cam.model, xy, pose[:, 3], car.length, car.width, car.height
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
    pmap.save(opts.out)
    return pmap
