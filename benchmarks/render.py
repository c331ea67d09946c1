"""``vtwin bench render``: frames per second of one virtual camera on one core.

A scene of our town with vehicles placed on the manoeuvres in view (``--vehicles``, default 30),
rendered with shadows, occluders and noise; OpenCV is held to one thread. Encoding is timed
separately (mp4v), as it is the codec's cost, not the renderer's.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vtwin.benchmarks import add_json_argument, print_result
from vtwin.twin.layout import TwinLayout, default_zones, manoeuvres, place_cameras
from vtwin.twin.network import Network, build_default_network
from vtwin.twin.render import LIGHTINGS, CameraRenderer, StaticScene
from vtwin.twin.scenario import TwinWorld
from vtwin.twin.traffic import VEHICLE_TYPES

SIZE = (1280, 720)
VEHICLES = 30
FRAMES = 100


def measure(
    width: int = SIZE[0],
    height: int = SIZE[1],
    n_vehicles: int = VEHICLES,
    frames: int = FRAMES,
    seed: int = 0,
) -> dict[str, Any]:
    """Median per-frame render and encode times, as frames per second."""
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory(prefix="vtwin-bench-") as tmp:
        net = Network.load(build_default_network(Path(tmp)))
        zones = default_zones(net)
        layout = TwinLayout(
            str(net.file),
            tuple(zones),
            tuple(place_cameras(zones, net, None, width, height)),
            tuple(m for z in zones for m in manoeuvres(net, z)),
        )
        world = TwinWorld.build(net, layout)
        scene = StaticScene.from_network(net)
        cam = layout.cameras[0]
        renderer = CameraRenderer(cam.model, scene, LIGHTINGS["day"], seed=seed)
        rng = np.random.default_rng(seed)
        in_zone = [world.paths[m.id] for m in layout.manoeuvres if m.zone == cam.zone]
        rows: list[tuple[int, str, tuple[int, int, int], float, float, float, float, float, float]]
        rows = []
        for k in range(n_vehicles):
            path = in_zone[k % len(in_zone)]
            s = rng.uniform(0.3, 0.7) * path.length
            xy = path.at(s)
            tan = path.tangent(s)
            vt = VEHICLE_TYPES[k % len(VEHICLE_TYPES)]
            rows.append(
                (
                    k,
                    vt.id,
                    (90, 140, 200),
                    float(xy[0]),
                    float(xy[1]),
                    float(np.arctan2(tan[1], tan[0])),
                    vt.length,
                    vt.width,
                    vt.height,
                )
            )
        speed = rng.uniform(8, 12, n_vehicles)
        render_t, encode_t, visible = [], [], []
        writer = cv2.VideoWriter(
            str(Path(tmp) / "bench.mp4"), cv2.VideoWriter.fourcc(*"mp4v"), 20.0, (width, height)
        )
        for _ in range(frames):
            rows = [
                (*r[:3], r[3] + v / 20.0 * np.cos(r[5]), r[4] + v / 20.0 * np.sin(r[5]), *r[5:])
                for r, v in zip(rows, speed.tolist(), strict=True)
            ]
            t0 = time.perf_counter()
            fr = renderer.render(rows)
            t1 = time.perf_counter()
            writer.write(fr.image)
            t2 = time.perf_counter()
            render_t.append(t1 - t0)
            encode_t.append(t2 - t1)
            visible.append(len(fr.vehicle))
        writer.release()
    return {
        "size": [width, height],
        "vehicles_placed": n_vehicles,
        "vehicles_drawn_median": float(np.median(visible)),
        "render_fps_1core": 1.0 / float(np.median(render_t)),
        "encode_fps_1core": 1.0 / float(np.median(encode_t)),
        "render_ms_p50": float(np.median(render_t)) * 1e3,
        "render_ms_p95": float(np.percentile(render_t, 95)) * 1e3,
    }


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from vtwin.twin.suite import image_size

    p = sub.add_parser("render", help="virtual camera frames per second on one core")
    add_json_argument(p)
    p.add_argument("--size", type=image_size, default=SIZE, help="image size WxH")
    p.add_argument("--vehicles", type=int, default=VEHICLES, help="vehicles placed in view")
    p.add_argument("--frames", type=int, default=FRAMES, help="frames to time")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    width, height = args.size
    print_result(measure(width, height, args.vehicles, args.frames), args.json)
    return 0
