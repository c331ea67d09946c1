"""``vtwin twin suite``: a site, K scenarios, their videos and ground truth, deterministic by seed.

Layout of ``DIR``::

    site.yaml        cameras (model + derived homography), zones: the common/site.py format
    layout.json      the twin's view: network file, zones, cameras, manoeuvres (paths)
    net/             the SUMO network (our town, or a copy of --net)
    manifest.json    {"scenarios": [{"id", "label", "duration_s", "fps", "collisions", ...}]}
    <id>/cam<k>.mp4  one video per camera (unless --no-video)
    <id>/sub/cam<k>.mp4  with --substream: each camera's low-resolution second stream, as an IP
                     camera offers one for analytics (``vtwin up --sources DIR/<id>/sub``)
    <id>/truth.msgpack  poses, footprints, routes, per-camera boxes and visibility, collisions
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from vtwin.common.geometry import apply_homography
from vtwin.common.progress import bar_disabled
from vtwin.common.site import DEFAULT_FPS, SiteConfig
from vtwin.twin.layout import (
    CameraSpec,
    TwinLayout,
    Zone,
    auto_zones,
    default_zones,
    manoeuvres,
    place_cameras,
    zone_at,
)
from vtwin.twin.network import Network, build_default_network
from vtwin.twin.render import LIGHTINGS, CameraRenderer, StaticScene
from vtwin.twin.scenario import (
    DRIVERS,
    KINDS,
    ScenarioPlan,
    TwinWorld,
    describe_conflict,
    simulate_scenario,
)
from vtwin.twin.truth import SUBSTREAM_DIR, CollisionEvent, ScenarioTruth

__all__ = [
    "add_parser",
    "run",
    "DEFAULT_MIX",
    "SuiteOptions",
    "build_site",
    "parse_mix",
    "generate_suite",
    "load_world",
    "render_scenario",
    "renderer_seed",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SuiteOptions:
    """Everything ``vtwin twin suite`` takes."""

    out: Path
    net: Path | None = None
    cameras: int = 4
    scenarios: int = 10
    seed: int = 0
    duration: float = 15.0
    fps: float = DEFAULT_FPS
    collision_share: float = 0.5
    video: bool = True
    width: int = 1280
    height: int = 720
    workers: int = 1
    progress: bool = True
    cameras_file: Path | None = None
    # Share of each conflict kind (scenario.KINDS); None: DEFAULT_MIX, over the kinds the
    # network can stage.
    mix: tuple[tuple[str, float], ...] | None = None
    drivers: str = "varied"  # background drivers: "varied" (imperfect) or SUMO's "perfect"
    min_px_per_m: float | None = None  # aim cameras so the top image row has this resolution
    # Also write each camera's sub-stream of this size (width, height) under <id>/sub/.
    substream: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.drivers not in DRIVERS:
            raise ValueError(f"drivers must be one of {', '.join(DRIVERS)}, got {self.drivers!r}")
        for kind, share in self.mix or ():
            if kind not in KINDS:
                raise ValueError(f"mix: unknown kind {kind!r} (known: {', '.join(KINDS)})")
            if not share >= 0:
                raise ValueError(f"mix: share of {kind} must be >= 0, got {share!r}")
        if self.mix is not None and not sum(s for _, s in self.mix) > 0:
            raise ValueError("mix: the shares must not all be 0")
        if self.cameras < 1:
            raise ValueError(f"cameras must be >= 1, got {self.cameras!r}")
        if self.scenarios < 1:
            raise ValueError(f"scenarios must be >= 1, got {self.scenarios!r}")
        if not 3.0 <= self.duration <= 600.0:
            raise ValueError(f"duration must be in [3, 600] s, got {self.duration!r}")
        if not 1.0 <= self.fps <= 120.0:
            raise ValueError(f"fps must be in [1, 120], got {self.fps!r}")
        if not 0.0 <= self.collision_share <= 1.0:
            raise ValueError(f"collision_share must be in [0, 1], got {self.collision_share!r}")
        if min(self.width, self.height) < 16 or max(self.width, self.height) > 4096:
            raise ValueError(f"image size must be 16..4096 px, got {self.width}x{self.height}")
        if self.substream is not None:
            sw, sh = self.substream
            if not (16 <= sw <= self.width and 16 <= sh <= self.height):
                raise ValueError(
                    f"substream must be 16 px to the image size ({self.width}x{self.height}), "
                    f"got {sw}x{sh}"
                )
            if not self.video:
                raise ValueError("substream needs the videos (not with no video)")


def cameras_from_file(file: Path, net: Network) -> tuple[str, list[Zone], list[CameraSpec]]:
    """Cameras given by the user: a site file (``common/site.py`` format) whose cameras have
    ``intrinsics`` and ``pose``; returns the site's name, zones and cameras.

    The file's names are kept: its ``site:`` (else ``twin``), its camera ids, and its zone ids.
    A camera whose optical axis meets the ground inside one of the file's zones belongs to it
    (the zone's centre and reach from its polygon); any other gets a zone ``Z<k>`` of its own,
    30 m across the junctions where its axis meets the ground. Sources are not kept: the twin
    renders each camera as ``<id>.mp4``."""
    site = SiteConfig.load(file)
    named = "site" in (yaml.safe_load(file.read_text()) or {})
    zones: dict[str, Zone] = {}
    cams = []
    for k, cam in enumerate(site.cameras):
        model = cam.pinhole()
        if model is None:
            raise ValueError(f"{file}: cameras[{k}] needs 'intrinsics' and 'pose' for the twin")
        centre = apply_homography(model.image_to_world(), [[model.cx, model.cy]])[0]
        if not np.all(np.isfinite(centre)) or model.pitch_deg <= 1.0:
            raise ValueError(f"{file}: cameras[{k}] does not look at the ground")
        mine = next((z for z in site.zones if z.contains(centre)[0]), None)
        if mine is not None:
            poly = np.asarray(mine.polygon, dtype=np.float64)
            mid = poly.mean(axis=0)
            reach = float(np.max(np.linalg.norm(poly - mid, axis=1)))
            zone = zone_at(net, mine.id, (float(mid[0]), float(mid[1])), reach)
        else:
            zone = zone_at(net, f"Z{k + 1}", (float(centre[0]), float(centre[1])), 30.0)
        zones.setdefault(zone.id, zone)
        cams.append(CameraSpec(cam.id, zone.id, model))
    return (site.site if named else "twin"), list(zones.values()), cams


def build_site(
    out: Path,
    net_file: Path | None = None,
    n_cameras: int = 4,
    width: int = 1280,
    height: int = 720,
    cameras_file: Path | None = None,
    min_px_per_m: float | None = None,
    fps: float = DEFAULT_FPS,
) -> TwinLayout:
    """Network, zones, cameras and manoeuvres; writes ``site.yaml`` (cameras at ``fps``)
    and ``layout.json``.

    Cameras come from ``cameras_file`` when given, else they are placed automatically.
    """
    out.mkdir(parents=True, exist_ok=True)
    net_dir = out / "net"
    if net_file is None:
        net_path = build_default_network(net_dir)
        net = Network.load(net_path)
        zones = default_zones(net)
    else:
        net_dir.mkdir(parents=True, exist_ok=True)
        net_path = net_dir / Path(net_file).name
        if Path(net_file).resolve() != net_path.resolve():
            shutil.copyfile(net_file, net_path)
        net = Network.load(net_path)
        zones = auto_zones(net, n_cameras)
    name = "twin"
    if cameras_file is not None:
        name, zones, cams = cameras_from_file(cameras_file, net)
    else:
        cams = place_cameras(zones, net, n_cameras, width, height, min_px_per_m=min_px_per_m)
    layout = TwinLayout(
        net_file=str(net_path.relative_to(out)),
        zones=tuple(zones),
        cameras=tuple(cams),
        manoeuvres=tuple(m for z in zones for m in manoeuvres(net, z)),
    )
    if not layout.manoeuvres:
        raise ValueError(f"{net_path}: no routes pass through the camera zones")
    layout.save(out / "layout.json")
    layout.site_config(name=name, fps=fps).save(out / "site.yaml")
    return layout


# Rear-end crashes are the most common kind at junctions; then failures to yield.
DEFAULT_MIX = (("rear-end", 0.3), ("red-light", 0.2), ("failure-to-yield", 0.3), ("merge", 0.2))


def parse_mix(text: str) -> tuple[tuple[str, float], ...]:
    """``--mix rear-end=0.3,merge=0.2,...`` as ``((kind, share), ...)``."""
    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        kind, sep, value = part.partition("=")
        try:
            share = float(value) if sep else 1.0
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r}: a share must be a number") from None
        out.append((kind.strip(), share))
    if not out:
        raise argparse.ArgumentTypeError("give kind=share pairs, e.g. rear-end=0.5,merge=0.5")
    return tuple(out)


def _kinds(n: int, mix: tuple[tuple[str, float], ...], available: tuple[str, ...]) -> list[str]:
    """A kind per scenario, spread so that consecutive pairs of scenarios (one collision and
    one near miss where the labels alternate) share a kind; shares as ``mix``, renormalised
    over the ``available`` kinds."""
    wanted = dict(mix)
    missing = [k for k, s in wanted.items() if s > 0 and k not in available]
    if missing and len(missing) == len([s for s in wanted.values() if s > 0]):
        raise ValueError(
            f"this network can stage none of {', '.join(missing)} (it can: {', '.join(available)})"
        )
    shares = {k: s for k, s in wanted.items() if k in available and s > 0}
    total = sum(shares.values())
    pairs = -(-n // 2)
    credit = {k: 0.0 for k in shares}
    seq = []
    for _ in range(pairs):  # smooth weighted round robin
        for k in credit:
            credit[k] += shares[k] / total
        best = max(credit, key=lambda k: credit[k])
        credit[best] -= 1.0
        seq.append(best)
    return [seq[k // 2] for k in range(n)]


def _labels(n: int, share: float) -> list[str]:
    """``round(n * share)`` collision labels spread evenly through the suite."""
    n_col = int(round(n * share))
    return ["collision" if (k + 1) * n_col // n > k * n_col // n else "safe" for k in range(n)]


def renderer_seed(camera_index: int, lighting: str) -> int:
    """Seed of a camera's sensor noise under one lighting (the same in every scenario)."""
    return 1000 * camera_index + sorted(LIGHTINGS).index(lighting)


def render_scenario(
    world: TwinWorld,
    scene: StaticScene,
    truth: ScenarioTruth,
    out_dir: Path | None,
    lighting: str,
    video: bool,
    renderers: dict[tuple[str, str], CameraRenderer],
    substream: tuple[int, int] | None = None,
) -> None:
    """Fill the truth's per-camera boxes; write one video per camera when ``video``, and its
    ``substream`` (width, height) under ``sub/`` when given.

    Renderers are cached per camera and lighting; each is seeded by those alone and restarted
    per scenario, so a video does not depend on which scenarios a worker process ran before.
    """
    cams = world.layout.cameras
    truth.cameras = [c.id for c in cams]
    bf, bv, bc, bb = [], [], [], []
    for ci, cam in enumerate(cams):
        key = (cam.id, lighting)
        if key not in renderers:
            renderers[key] = CameraRenderer(
                cam.model, scene, LIGHTINGS[lighting], seed=renderer_seed(ci, lighting)
            )
        r = renderers[key]
        r.restart()
        writer = sub = None
        if video and out_dir is not None:
            writer = _video_writer(out_dir / f"{cam.id}.mp4", truth.fps, cam.model.width,
                                   cam.model.height)  # fmt: skip
            if substream is not None:
                (out_dir / SUBSTREAM_DIR).mkdir(exist_ok=True)
                sub = _video_writer(out_dir / SUBSTREAM_DIR / f"{cam.id}.mp4", truth.fps,
                                    *substream)  # fmt: skip
        for k in range(len(truth.frame_times)):
            rows = truth.render_rows(k)
            fr = r.render(rows, draw=writer is not None)
            if writer is not None:
                writer.write(fr.image)
            if sub is not None:
                sub.write(cv2.resize(fr.image, substream, interpolation=cv2.INTER_AREA))
            bf.append(np.full(len(fr.vehicle), k, dtype=np.int32))
            bv.append(fr.vehicle)
            bc.append(np.full(len(fr.vehicle), ci, dtype=np.int32))
            bb.append(fr.boxes)
        for w in (writer, sub):
            if w is not None:
                w.release()
    truth.box_frame = np.concatenate(bf).astype(np.int32)
    truth.box_vehicle = np.concatenate(bv).astype(np.int32)
    truth.box_camera = np.concatenate(bc).astype(np.int32)
    truth.box = np.asarray(np.round(np.vstack(bb), 3), dtype=np.float64)


def _video_writer(path: Path, fps: float, width: int, height: int) -> cv2.VideoWriter:
    return cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (width, height))


# ---- worker processes (spawned: libsumo is one simulation per process) --------------------------

_WORLD: TwinWorld | None = None
_SCENE: StaticScene | None = None
_RENDERERS: dict[tuple[str, str], CameraRenderer] = {}


def load_world(out: Path) -> tuple[TwinWorld, StaticScene]:
    """The world and static scene of a suite folder."""
    layout = TwinLayout.load(out / "layout.json")
    net = Network.load(out / layout.net_file)
    return TwinWorld.build(net, layout), StaticScene.from_network(net, seed=0)


def _init_worker(out: str) -> None:
    global _WORLD, _SCENE
    cv2.setNumThreads(1)
    _WORLD, _SCENE = load_world(Path(out))
    _RENDERERS.clear()


Job = tuple[str, str, int, float, float, bool, str, str, str, tuple[int, int] | None]


def _one(job: Job) -> dict[str, Any]:
    sid, label, seed, duration, fps, video, out, kind, drivers, substream = job
    assert _WORLD is not None and _SCENE is not None
    plan, truth = simulate_scenario(
        _WORLD, sid, label, seed, duration, fps, kind=kind, drivers=drivers
    )
    lighting = sorted(LIGHTINGS)[seed % len(LIGHTINGS)]
    sdir = Path(out) / sid
    sdir.mkdir(parents=True, exist_ok=True)
    render_scenario(_WORLD, _SCENE, truth, sdir, lighting, video, _RENDERERS, substream)
    truth.save(sdir / "truth.msgpack")
    return {
        "id": sid,
        "label": label,
        "duration_s": duration,
        "fps": fps,
        "seed": plan.seed,
        "lighting": lighting,
        "draws": (plan.seed - seed) // 1000 + 1,
        "conflict": {
            "zone": plan.conflict.zone,
            "paths": [plan.conflict.a, plan.conflict.b],
            "vehicles": ["s0", "s1"],
            "planned_meeting_t": round(plan.meet_t, 3),
            **describe_conflict(_WORLD, plan, truth),
        },
        "collisions": [
            {
                "t": round(c.t, 3),
                "ids": list(c.ids),
                "at": [round(c.at[0], 3), round(c.at[1], 3)],
                "reported_by_sumo": c.reported_by_sumo,
                "kind": _collision_kind(plan, truth, c),
            }
            for c in truth.collisions
        ],
        "vehicles": len(truth.vehicles),
    }


def _collision_kind(plan: ScenarioPlan, truth: ScenarioTruth, c: CollisionEvent) -> str:
    """The conflict pair's collision is the scenario's kind; another one is named by the
    vehicles' headings at contact (SSAM's angles: under 30 degrees rear-end, over 85
    crossing, between merge)."""
    if set(c.ids) == {"s0", "s1"} and plan.kind != "scripted":
        return str(plan.kind)
    vi, pose = truth.frame(truth.frame_at(c.t))
    idx = {truth.vehicles[int(v)].vid: i for i, v in enumerate(vi)}
    if not all(v in idx for v in c.ids):
        return "unknown"
    ha, hb = (pose[idx[v], 2] for v in c.ids)
    angle = abs(math.degrees(math.atan2(math.sin(ha - hb), math.cos(ha - hb))))
    return "rear-end" if angle < 30 else ("crossing" if angle > 85 else "merge")


def generate_suite(opts: SuiteOptions) -> dict[str, Any]:
    """Build the site and every scenario; returns the manifest (also written to disk)."""
    out = opts.out
    layout = build_site(
        out,
        opts.net,
        opts.cameras,
        opts.width,
        opts.height,
        opts.cameras_file,
        opts.min_px_per_m,
        opts.fps,
    )
    labels = _labels(opts.scenarios, opts.collision_share)
    # Which kinds the network can stage needs its conflicts, not the rendered scene.
    world = TwinWorld.build(Network.load(out / layout.net_file), layout)
    kinds = _kinds(opts.scenarios, opts.mix or DEFAULT_MIX, world.kinds())
    jobs = [
        (
            f"s{k:03d}",
            labels[k],
            opts.seed * 100003 + k,
            opts.duration,
            opts.fps,
            opts.video,
            str(out),
            kinds[k],
            opts.drivers,
            opts.substream,
        )
        for k in range(opts.scenarios)
    ]
    results: list[dict[str, Any]] = []
    bar = tqdm(
        total=len(jobs),
        desc="scenarios",
        unit="scn",
        disable=bar_disabled(opts.progress),
        file=sys.stderr,
    )
    if opts.workers <= 1:
        _init_worker(str(out))
        for job in jobs:
            results.append(_one(job))
            bar.update()
    else:
        with ProcessPoolExecutor(
            opts.workers,
            mp_context=get_context("spawn"),
            initializer=_init_worker,
            initargs=(str(out),),
        ) as pool:
            for res in pool.map(_one, jobs):
                results.append(res)
                bar.update()
    bar.close()
    manifest = {
        "version": 1,
        "site": "site.yaml",
        "seed": opts.seed,
        "cameras": opts.cameras,
        "image_size": [opts.width, opts.height],
        **({"substream": list(opts.substream)} if opts.substream else {}),
        "drivers": opts.drivers,
        "mix": dict(opts.mix or DEFAULT_MIX),
        "scenarios": results,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True))
    return manifest


def image_size(text: str) -> tuple[int, int]:
    """``--size WxH`` (e.g. ``1280x720``) as ``(width, height)``."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must look like 1280x720, got {text!r}") from None
    return width, height


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "suite",
        help="generate a site and K scenarios with videos and ground truth",
        description="Write DIR/site.yaml, DIR/manifest.json and per scenario DIR/<id>/cam<k>.mp4 "
        "and DIR/<id>/truth.msgpack. Same seed, same manifest and truth, byte for byte.",
    )
    d = SuiteOptions
    p.add_argument("--out", type=Path, required=True, help="output folder DIR")
    p.add_argument(
        "--net", type=Path, default=d.net, help="any SUMO .net.xml (default: our four-zone town)"
    )
    p.add_argument("--cameras", type=int, default=d.cameras, help="number of cameras")
    p.add_argument("--scenarios", type=int, default=d.scenarios, help="number of scenarios K")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed")
    p.add_argument("--duration", type=float, default=d.duration, help="seconds per scenario")
    p.add_argument("--fps", type=float, default=d.fps, help="frames per second")
    p.add_argument(
        "--collision-share",
        type=float,
        default=d.collision_share,
        help="share of collision scenarios (the rest are near misses)",
    )
    p.add_argument("--no-video", action="store_true", help="ground truth only, no videos")
    p.add_argument(
        "--size",
        type=image_size,
        default=(d.width, d.height),
        help=f"image size WxH (default {d.width}x{d.height}; e.g. 2048x2048)",
    )
    p.add_argument(
        "--substream",
        type=image_size,
        default=d.substream,
        help="also write each camera's low-resolution stream WxH (e.g. 640x360) under "
        "DIR/<id>/sub/, as an IP camera's sub-stream for detection: a quarter of the decoding",
    )
    p.add_argument("--workers", type=int, default=d.workers, help="parallel processes")
    p.add_argument(
        "--mix",
        type=parse_mix,
        default=d.mix,
        help="share of each conflict kind, e.g. rear-end=0.3,red-light=0.2,"
        "failure-to-yield=0.3,merge=0.2 (the default; kinds the network cannot stage are "
        "left out); scripted=1 is the original constant-speed pair",
    )
    p.add_argument(
        "--min-px-per-m",
        type=float,
        default=d.min_px_per_m,
        help="aim the cameras steeply enough that the top image row sees the ground at this "
        "many pixels per metre (the far field, where vehicles are too small to detect, is left "
        "out); default: the zone centre in the image centre",
    )
    p.add_argument(
        "--drivers",
        choices=DRIVERS,
        default=d.drivers,
        help="background drivers: varied (imperfection, reaction times, speed factors, some "
        "impatient) or SUMO's perfect ones",
    )
    p.add_argument(
        "--cameras-file",
        type=Path,
        default=d.cameras_file,
        help="your site file: its cameras (intrinsics + pose) instead of automatic placement, "
        "its site name, camera and zone ids kept (sources become the twin's renders); give "
        "--net, a SUMO network of your junction in the site's frame",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    width, height = args.size
    opts = SuiteOptions(
        out=args.out,
        net=args.net,
        cameras=args.cameras,
        scenarios=args.scenarios,
        seed=args.seed,
        duration=args.duration,
        fps=args.fps,
        collision_share=args.collision_share,
        video=not args.no_video,
        width=width,
        height=height,
        workers=args.workers,
        cameras_file=args.cameras_file,
        mix=args.mix,
        drivers=args.drivers,
        min_px_per_m=args.min_px_per_m,
        substream=args.substream,
    )
    manifest = generate_suite(opts)
    n_col = sum(len(s["collisions"]) for s in manifest["scenarios"])
    labels = [s["label"] for s in manifest["scenarios"]]
    kinds: dict[str, int] = {}
    for sc in manifest["scenarios"]:
        kinds[sc["conflict"]["kind"]] = kinds.get(sc["conflict"]["kind"], 0) + 1
    redrawn = sum(1 for sc in manifest["scenarios"] if sc["draws"] > 1)
    print(
        f"wrote {args.out}/manifest.json: {labels.count('collision')} collision and "
        f"{labels.count('safe')} safe scenarios, {n_col} collisions; kinds "
        + ", ".join(f"{k} {n}" for k, n in sorted(kinds.items()))
        + f"; {redrawn} redrawn"
    )
    return 0
