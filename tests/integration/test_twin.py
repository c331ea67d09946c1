"""The SUMO twin end to end: real SUMO runs, real renders, real files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial import cKDTree

from tests.helpers import SMALL_SUITE, netgenerate, vtwin
from vtwin.common.geometry import apply_homography
from vtwin.common.paths import PathMap
from vtwin.common.site import SiteConfig
from vtwin.twin.network import Network
from vtwin.twin.render import CameraRenderer, Lighting
from vtwin.twin.suite import SuiteOptions, generate_suite, load_world
from vtwin.twin.truth import ScenarioTruth, footprint, footprints_overlap

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_suite_has_the_documented_layout(small_suite: Path) -> None:
    manifest = json.loads((small_suite / "manifest.json").read_text())
    labels = sorted(s["label"] for s in manifest["scenarios"])
    assert labels == ["collision", "safe"]
    for s in manifest["scenarios"]:
        assert {"id", "label", "duration_s", "fps", "collisions"} <= set(s)
        for k in range(1, 5):
            cap = cv2.VideoCapture(str(small_suite / s["id"] / f"cam{k}.mp4"))
            assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 80
            assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 640
            cap.release()
        assert (small_suite / s["id"] / "truth.msgpack").exists()
    site = SiteConfig.load(small_suite / "site.yaml")
    assert [c.id for c in site.cameras] == ["cam1", "cam2", "cam3", "cam4"]
    assert [z.id for z in site.zones] == ["A", "B", "C", "D"]


def test_every_manoeuvre_runs_on_to_and_from_out_of_view(small_suite: Path) -> None:
    """A route through a zone is run on, through connected edges and no U-turn, back to a
    start and on to an end that no camera sees, and the lead-in is measured along it."""
    world, _ = load_world(small_suite)
    rng = np.random.default_rng(0)
    led = 0
    for m in world.layout.manoeuvres:
        for _ in range(3):
            route, lead = world.through(m.edges, rng)
            k = route.index(m.edges[0])
            assert route[k : k + len(m.edges)] == m.edges
            for a, b in zip(route, route[1:], strict=False):
                assert b in world.net.successors(a)
                assert world.net.edges[b].to_node != world.net.edges[a].from_node
            assert world.out_of_view[route[0]][0] and world.out_of_view[route[-1]][1]
            lanes = sum(world.net.edges[e].lanes[0].length for e in route[:k])
            assert (lead > 0) == (k > 0) and lead >= lanes - 1e-6
            led += k > 0
    assert led  # some manoeuvres start in view (on an edge between two zones)


def test_no_vehicle_appears_or_vanishes_in_view(small_suite: Path) -> None:
    """Each vehicle is there from the first frame or comes in from out of every view, and is
    there to the last or leaves out of view: SUMO inserts and removes it at its route's ends."""
    from vtwin.twin.scenario import _seen

    world, _ = load_world(small_suite)
    cams = [c.model for c in world.layout.cameras]
    came = 0
    for sid in ("s000", "s001"):
        truth = ScenarioTruth.load(small_suite / sid / "truth.msgpack")
        last = len(truth.frame_times) - 1
        for k in range(len(truth.vehicles)):
            frames, pose = (
                truth.pose_frame[truth.pose_vehicle == k],
                truth.pose[truth.pose_vehicle == k],
            )
            if frames.min() > 0:
                came += 1
                assert not _seen(cams, (pose[0, 0], pose[0, 1]), 0.0), truth.vehicles[k].vid
            if frames.max() < last:
                assert not _seen(cams, (pose[-1, 0], pose[-1, 1]), 0.0), truth.vehicles[k].vid
    assert came


def test_generation_is_deterministic(small_suite: Path, tmp_path: Path) -> None:
    """Same seed, same manifest and truth, byte for byte (videos skipped here)."""
    again = tmp_path / "again"
    generate_suite(SuiteOptions(out=again, **{**SMALL_SUITE, "video": False}))
    assert (again / "manifest.json").read_bytes() == (small_suite / "manifest.json").read_bytes()
    for sid in ("s000", "s001"):
        assert (again / sid / "truth.msgpack").read_bytes() == (
            small_suite / sid / "truth.msgpack"
        ).read_bytes()


def test_collisions_are_confirmed_by_footprint_overlap_and_safe_has_none(
    small_suite: Path,
) -> None:
    manifest = json.loads((small_suite / "manifest.json").read_text())
    for s in manifest["scenarios"]:
        truth = ScenarioTruth.load(small_suite / s["id"] / "truth.msgpack")
        vid = {v.vid: k for k, v in enumerate(truth.vehicles)}
        if s["label"] == "safe":
            assert s["collisions"] == []
            for k in range(len(truth.frame_times)):
                vi, pose = truth.frame(k)
                fps_ = [
                    footprint(p[0], p[1], p[2], truth.vehicles[v].length, truth.vehicles[v].width)
                    for v, p in zip(vi, pose, strict=True)
                ]
                for i in range(len(fps_)):
                    for j in range(i + 1, len(fps_)):
                        if np.hypot(*(pose[i, :2] - pose[j, :2])) < 15:
                            assert not footprints_overlap(fps_[i], fps_[j])
            continue
        assert any(set(c["ids"]) == {"s0", "s1"} for c in s["collisions"])
        assert len({tuple(c["ids"]) for c in s["collisions"]}) == len(s["collisions"])  # by pair
        for c in s["collisions"]:
            k = int(np.argmin(np.abs(truth.frame_times - c["t"])))
            vi, pose = truth.frame(k)
            rows = {int(v): p for v, p in zip(vi, pose, strict=True)}
            a, b = (vid[i] for i in c["ids"])
            fa = footprint(*rows[a][:3], truth.vehicles[a].length, truth.vehicles[a].width)
            fb = footprint(*rows[b][:3], truth.vehicles[b].length, truth.vehicles[b].width)
            assert footprints_overlap(fa, fb)


def test_camera_homographies_round_trip_on_the_ground(small_suite: Path) -> None:
    """world -> image -> world within 5 cm, for every camera's written homography."""
    site = SiteConfig.load(small_suite / "site.yaml")
    world, _ = load_world(small_suite)
    rng = np.random.default_rng(1)
    for cam, spec in zip(site.cameras, world.layout.cameras, strict=True):
        z = np.asarray(world.zone(spec.zone).center)
        pts = z + rng.uniform(-20, 20, (100, 2))
        px = apply_homography(spec.model.world_to_image(), pts)
        back = apply_homography(cam.image_to_world(), px)
        assert np.max(np.hypot(*(back - pts).T)) < 0.05


def test_every_rendered_vehicle_pixel_lies_inside_its_truth_box(small_suite: Path) -> None:
    world, scene = load_world(small_suite)
    no_shadow = Lighting("test", 135.0, 50.0, 0.6, 0.5, (1.0, 1.0, 1.0), 1.0, 0.0)
    truth = ScenarioTruth.load(small_suite / "s001" / "truth.msgpack")
    k = len(truth.frame_times) // 2
    checked = 0
    for cam in world.layout.cameras:
        r = CameraRenderer(cam.model, scene, no_shadow)
        for row in truth.render_rows(k):
            fr = r.render(
                [row],
                noise=False,
            )
            if not len(fr.vehicle):
                continue
            changed = np.any(fr.image != r.background, axis=2)
            ys, xs = np.nonzero(changed)
            x1, y1, x2, y2, vis = fr.boxes[0]
            if vis < 0.05:
                continue
            assert xs.min() >= np.floor(x1) - 1 and xs.max() <= np.ceil(x2) + 1
            assert ys.min() >= np.floor(y1) - 1 and ys.max() <= np.ceil(y2) + 1
            checked += 1
    assert checked >= 3


def test_truth_boxes_match_the_videos(small_suite: Path) -> None:
    """The saved boxes of a frame hold vehicles: the video differs from the empty road there."""
    world, scene = load_world(small_suite)
    manifest = json.loads((small_suite / "manifest.json").read_text())
    info = manifest["scenarios"][1]
    truth = ScenarioTruth.load(small_suite / info["id"] / "truth.msgpack")
    cap = cv2.VideoCapture(str(small_suite / info["id"] / "cam3.mp4"))
    k = 40
    cap.set(cv2.CAP_PROP_POS_FRAMES, k)
    ok, img = cap.read()
    cap.release()
    assert ok
    from vtwin.twin.render import LIGHTINGS

    empty = CameraRenderer(world.layout.cameras[2].model, scene, LIGHTINGS[info["lighting"]])
    diff = np.abs(img.astype(int) - empty.background.astype(int)).sum(axis=2)
    _, boxes = truth.boxes(k, 2)
    for b in boxes[boxes[:, 4] > 0.6]:
        x1, y1, x2, y2 = (int(round(v)) for v in b[:4])
        assert diff[y1:y2, x1:x2].mean() > 20


def test_preview_and_paths_build_from_the_command_line(small_suite: Path) -> None:
    png = small_suite / "preview.png"
    paths = small_suite / "paths.json"
    for args in (
        ["twin", "preview", str(small_suite), "--out", str(png)],
        [
            "paths",
            "build",
            "--site",
            str(small_suite / "site.yaml"),
            "--out",
            str(paths),
            "--traversals",
            "3",
        ],
    ):
        res = subprocess.run(
            [sys.executable, "-m", "vtwin.cli", *args],
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
        assert res.returncode == 0, res.stderr
    img = cv2.imread(str(png))
    assert img.shape == (720, 1280, 3)
    pmap = PathMap.load(paths)
    world, _ = load_world(small_suite)
    assert set(pmap.ids) == set(world.paths)
    dev = np.concatenate([cKDTree(world.paths[p.id].points).query(p.points)[0] for p in pmap.paths])
    assert np.median(dev) < 0.5  # observed through cameras, projected, fused (Alg. 1)


@pytest.mark.parametrize("kind", ["grid", "spider"])
def test_any_netgenerate_network_gives_a_site_suite_and_path_map(kind: str, tmp_path: Path) -> None:
    net = netgenerate(kind, tmp_path / f"{kind}.net.xml")
    out = tmp_path / "suite"
    manifest = generate_suite(
        SuiteOptions(
            out=out,
            net=net,
            scenarios=2,
            seed=2,
            duration=8.0,
            fps=10.0,
            video=False,
            progress=False,
        )
    )
    assert any(s["collisions"] for s in manifest["scenarios"])
    site = SiteConfig.load(out / "site.yaml")
    assert len(site.cameras) == 4
    Network.load(out / "net" / net.name)
    from vtwin.twin.pathbuild import PathBuildOptions, build_paths

    pmap = build_paths(
        PathBuildOptions(
            site=out / "site.yaml", out=out / "paths.json", traversals=2, progress=False
        )
    )
    assert len(pmap) >= 8


def test_eval_from_truth_prints_the_documented_metrics(small_suite: Path) -> None:
    res = vtwin("eval", str(small_suite), "--json", timeout=600)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    for key in (
        "collision_recall",
        "false_alarm_rate",
        "median_lead_s",
        "mota",
        "idf1",
        "hota",
        "scenarios",
        "collisions",
    ):
        assert key in out
    assert out["scenarios"] == 2 and out["collisions"] >= 1
    assert 0.0 <= out["collision_recall"] <= 1.0
    assert out["mota"] > 0.5  # noised truth boxes: tracking must mostly work
    assert {s["label"] for s in out["per_scenario"]} == {"collision", "safe"}


def test_a_suite_at_10_fps_says_so_and_eval_tracks_it_at_that_rate(tmp_path: Path) -> None:
    """Cameras at 10 fps: the site file says fps 10 (the tracker ticks at that rate, the
    thresholds' seconds are counted in its ticks) and eval tracks it and sees its collision; a site
    file whose fps is not the scenarios' rate is refused, naming both."""
    out = tmp_path / "f10"
    only_crash = {"scenarios": 1, "collision_share": 1.0}
    generate_suite(
        SuiteOptions(out=out, **{**SMALL_SUITE, **only_crash, "video": False, "fps": 10.0})
    )
    site = SiteConfig.load(out / "site.yaml")
    assert site.fps == 10.0 and site.thresholds.prediction(site.fps).history_k == 1
    res = vtwin("eval", str(out), "--json", timeout=600)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    assert got["mota"] > 0.5 and got["collision_recall_any_p"] == 1.0
    doc = yaml.safe_load((out / "site.yaml").read_text())
    (out / "site.yaml").write_text(yaml.safe_dump({**doc, "fps": 20.0}))
    res = vtwin("eval", str(out), "--json", timeout=600)
    assert res.returncode == 1
    assert "fps 20" in res.stderr and "rendered at 10 fps" in res.stderr


def test_cameras_can_be_read_from_a_camera_list(tmp_path: Path) -> None:
    """--cameras-file: the user's cameras, each zone where its optical axis meets the ground."""
    import yaml

    net = netgenerate("grid", tmp_path / "grid.net.xml")
    cams = []
    for k, (x, y) in enumerate([(120.0, 120.0), (240.0, 120.0)]):
        cams.append(
            {
                "id": f"pole{k}",
                "image_size": [640, 360],
                "intrinsics": {"fx": 320.0, "fy": 320.0, "cx": 320.0, "cy": 180.0},
                "pose": {
                    "position": [x - 21.2132, y - 21.2132, 30.0],
                    "yaw_deg": 45.0,
                    "pitch_deg": 45.0,
                },
            }
        )
    file = tmp_path / "cams.yaml"
    file.write_text(yaml.safe_dump({"cameras": cams}))
    out = tmp_path / "suite"
    manifest = generate_suite(
        SuiteOptions(
            out=out,
            net=net,
            scenarios=1,
            seed=3,
            duration=8.0,
            fps=10.0,
            video=False,
            progress=False,
            cameras_file=file,
            collision_share=1.0,
        )
    )
    site = SiteConfig.load(out / "site.yaml")
    assert [c.id for c in site.cameras] == ["pole0", "pole1"]
    world, _ = load_world(out)
    centres = [world.zone(c.zone).center for c in world.layout.cameras]
    np.testing.assert_allclose(centres, [(120.0, 120.0), (240.0, 120.0)], atol=1.0)
    assert manifest["scenarios"][0]["collisions"]


def test_eval_runs_the_papers_method_on_the_same_observations(small_suite: Path) -> None:
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "vtwin.cli",
            "eval",
            str(small_suite),
            "--method",
            "paper",
            "--scenarios",
            "1",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["method"] == "paper" and out["scenarios"] == 1
    assert 0.0 <= out["mota"] <= 1.0 and 0.0 <= out["idf1"] <= 1.0


def test_eval_compares_every_method_on_the_same_video_detections_and_writes_a_report(
    small_suite: Path, tmp_path: Path
) -> None:
    """--method all --from video --out: one detector pass, seven methods on its output, a report
    with the tables, three plots and the worst cases as video; worker processes give the
    figures one process gives."""
    pytest.importorskip(
        "norfair", reason="the peers: pip install --no-deps -r requirements-peers.txt"
    )
    pytest.importorskip(
        "trackers", reason="the peers: pip install --no-deps -r requirements-peers.txt"
    )
    out = tmp_path / "report"
    args = ["eval", str(small_suite), "--from", "video", "--method", "all", "--json"]
    res = vtwin(*args, "--out", str(out), "--workers", "2", timeout=900)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    methods = ["ours", "kinematic", "paper", "ttc", "norfair", "bytetrack", "ocsort"]
    assert list(got["compare"]) == methods
    for m, s in got["compare"].items():
        assert 0.0 <= s["idf1"] <= 1.0 and s["ms_per_frame"] > 0, m
    assert got["method"] == "ours" and 0.0 <= got["det_map50"] <= 1.0
    per_cam = got["det_recall_per_camera"]
    assert sorted(per_cam) == ["cam1", "cam2", "cam3", "cam4"]
    assert all(0.0 <= r <= 1.0 for r in per_cam.values())
    assert min(per_cam.values()) <= got["det_recall"] <= max(per_cam.values())
    assert set(got["by_kind"]) == {"scripted"}
    cols = [c for sc in got["per_scenario"] for c in sc["collisions"]]
    assert cols and all(0.0 <= c["seen_s"] <= c["t"] for c in cols)
    # Tracked no earlier than seen: a track is matched only to a vehicle a camera sees.
    assert all(0.0 <= c["tracked_s"] <= c["seen_s"] for c in cols)
    assert got["seen_3s"]["tracked"] <= got["seen_3s"]["collisions"]
    assert got["seen_3s"]["of"] == len(cols)
    report = (out / "REPORT.md").read_text()
    assert "| ByteTrack + our prediction |" in report and "| collision_recall | >= 0.95 |" in report
    causes = got["false_alarm_causes"]
    assert (
        causes["false_alarm_rate_without_conflicts"]
        <= causes["false_alarm_rate_without_near_collisions"]
        <= got["false_alarm_rate"]
    )
    assert "without serious conflicts" in report
    assert causes["false_alarm_background_vanished"] <= causes["false_alarm_background"]
    assert "the twin removed in a camera's view" in report
    pairs = [f for sc in got["per_scenario"] for f in sc["false_pairs"]]
    assert all(set(f["vanished"]) <= set(f["ids"]) for f in pairs)
    assert "spurious (twin, off, unseen, phantom)" in report
    for png in ("detection_vs_lead", "detection_vs_false_alarms", "latency_per_stage"):
        img = cv2.imread(str(out / f"{png}.png"))
        assert img is not None and img.shape[0] > 200, png
    videos = sorted(p.name for p in out.glob("worst_*.mp4"))
    assert videos and all(f"]({v})" in report for v in videos)
    cap = cv2.VideoCapture(str(out / videos[0]))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 80  # 8 s at 10 fps
    cap.release()
    # Worker processes change nothing but the timings (cheaper to show from truth boxes).
    truth = ["eval", str(small_suite), "--method", "ours,norfair,ttc", "--json"]
    one, two = vtwin(*truth, timeout=600), vtwin(*truth, "--workers", "2", timeout=600)
    assert one.returncode == 0 and two.returncode == 0, one.stderr + two.stderr

    def figures(res: subprocess.CompletedProcess[str]) -> str:  # NaN compares as text
        doc = json.loads(res.stdout)["compare"]
        return json.dumps(
            {m: {k: v for k, v in s.items() if k != "ms_per_frame"} for m, s in doc.items()},
            sort_keys=True,
        )

    assert figures(one) == figures(two)


def test_eval_det_cache_gives_the_same_figures_without_the_detector(
    small_suite: Path, tmp_path: Path
) -> None:
    """--det-cache: the first run keeps the detector's messages per scenario, the second reads
    them back (same figures; keyed by the model's bytes, not its path, so a copy hits); a
    damaged entry is an error naming the file, not a silent re-detection."""
    cache = tmp_path / "detcache"
    args = ["eval", str(small_suite), "--from", "video", "--scenarios", "1", "--json"]
    first = vtwin(*args, "--det-cache", str(cache), timeout=600)
    assert first.returncode == 0, first.stderr
    (entry,) = cache.glob("*.msgpack")
    model = tmp_path / "copy.onnx"
    from vtwin.services.detector import default_model

    model.write_bytes(default_model().read_bytes())  # same bytes: same cache key
    second = vtwin(*args, "--det-cache", str(cache), "--model", str(model), timeout=600)
    assert second.returncode == 0, second.stderr

    def figures(res: subprocess.CompletedProcess[str]) -> str:
        doc = json.loads(res.stdout)
        drop = {"ms_per_frame", "stage_ms_p50", "stage_ms_p99"}
        return json.dumps({k: v for k, v in doc.items() if k not in drop}, sort_keys=True)

    assert figures(first) == figures(second)
    entry.write_bytes(b"\x93not a cache entry")
    bad = vtwin(*args, "--det-cache", str(cache), timeout=600)
    assert bad.returncode != 0
    assert entry.name in bad.stderr and "detection cache" in bad.stderr


def test_sub_streams_are_rendered_beside_the_videos_and_eval_scores_them(
    small_suite: Path, tmp_path: Path
) -> None:
    """--substream: each camera's lower-resolution stream under <id>/sub/, of the asked size
    and length; `vtwin eval --stream sub` detects on it, its boxes scaled back to the
    calibrated size (unscaled, they would match no truth box), and scores close to the main
    videos; a suite without sub-streams, or a bad size, is one clear line."""
    out = tmp_path / "sub"
    manifest = generate_suite(
        SuiteOptions(out=out, **{**SMALL_SUITE, "scenarios": 1, "substream": (480, 270)})
    )
    assert manifest["substream"] == [480, 270]
    sid = manifest["scenarios"][0]["id"]
    for k in range(1, 5):
        cap = cv2.VideoCapture(str(out / sid / "sub" / f"cam{k}.mp4"))
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 80
        assert (
            int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        ) == (
            480,
            270,
        )
        cap.release()
    scores = {}
    for stream in ("main", "sub"):
        res = vtwin("eval", str(out), "--from", "video", "--stream", stream, "--json", timeout=600)
        assert res.returncode == 0, res.stderr
        scores[stream] = json.loads(res.stdout)
    assert scores["sub"]["det_map50"] > 0.5
    assert scores["sub"]["det_map50"] >= scores["main"]["det_map50"] - 0.1, scores
    assert scores["sub"]["mota"] >= scores["main"]["mota"] - 0.1
    res = vtwin("eval", str(small_suite), "--from", "video", "--stream", "sub")
    assert res.returncode == 1 and "this suite has no sub-streams" in res.stderr
    assert "Traceback" not in res.stderr
    with pytest.raises(ValueError, match="substream must be 16 px to the image size"):
        SuiteOptions(out=tmp_path / "x", **{**SMALL_SUITE, "substream": (1280, 720)})


def test_paths_from_video_follow_the_paths_from_truth(small_suite: Path, tmp_path: Path) -> None:
    """Alg. 1 through the cameras: one rendered drive per route, the committed detector on
    every other frame, fused ground points labelled by the drive. Every route the truth
    build has comes out, nearly all within a metre of it. At 1280x720 the lengths agree
    within 3% and the median deviation is 0.1-0.6 m; at this suite's 640x360 far vehicles are
    under the 14 px the fusion keeps, so the video paths cover the near part of each route."""
    truth_file, video_file = tmp_path / "truth.json", tmp_path / "video.json"
    site = str(small_suite / "site.yaml")
    common = ["paths", "build", "--site", site, "--traversals", "1"]
    res = vtwin(*common, "--out", str(truth_file), timeout=600)
    assert res.returncode == 0, res.stderr
    res = vtwin(*common, "--out", str(video_file), "--from", "video", timeout=900)
    assert res.returncode == 0, res.stderr
    truth = {p.id: p for p in PathMap.load(truth_file).paths}
    video = PathMap.load(video_file)
    assert sorted(p.id for p in video.paths) == sorted(truth)
    medians = {}
    for p in video.paths:
        d, _ = cKDTree(truth[p.id].points).query(p.points)
        medians[p.id] = float(np.median(d))
        covered, _ = cKDTree(p.points).query(truth[p.id].points)
        assert np.mean(covered < 1.5) > 0.2, p.id
    # One drive per route: where the detector lost a car on a curve (here one route of 31)
    # the fused path bridges the gap and runs a few metres wide of the lane there.
    assert np.median(list(medians.values())) < 0.5
    assert np.mean([m < 1.0 for m in medians.values()]) >= 0.9, medians
    missing = tmp_path / "none.onnx"
    bad = vtwin(*common, "--out", str(tmp_path / "x.json"), "--from", "video", "--model",
                str(missing), timeout=300)  # fmt: skip
    assert bad.returncode == 1 and str(missing) in bad.stderr
    assert not (tmp_path / "x.json").exists()


def test_twin_net_writes_a_netgenerate_network(tmp_path: Path) -> None:
    out = tmp_path / "rand13.net.xml"
    res = vtwin("twin", "net", "--kind", "rand", "--seed", "13", "--out", str(out))
    assert res.returncode == 0, res.stderr
    from vtwin.twin.network import Network

    net = Network.load(out)
    assert len(net.junctions) > 5 and len(net.edges) > 5


def test_a_hand_written_site_goes_through_twin_suite_paths_build_and_eval(tmp_path: Path) -> None:
    """A user's one-camera site file (its own site name, camera and zone ids, an RTSP source)
    made into a twin suite of their junction's network, then `paths build` and `eval`, as the
    commands are typed: the user's names are kept all the way."""
    import yaml

    net = netgenerate("grid", tmp_path / "grid.net.xml")
    site_file = tmp_path / "mysite" / "site.yaml"
    site_file.parent.mkdir()
    site_file.write_text(
        yaml.safe_dump(
            {
                "site": "elm-street",
                "cameras": [
                    {
                        "id": "north-pole",
                        "source": "rtsp://cams.local/north",
                        "image_size": [640, 360],
                        "intrinsics": {"fx": 320.0, "fy": 320.0, "cx": 320.0, "cy": 180.0},
                        "pose": {
                            "position": [98.7868, 98.7868, 30.0],
                            "yaw_deg": 45.0,
                            "pitch_deg": 45.0,
                        },
                    }
                ],
                "zones": [
                    {"id": "junction", "polygon": [[95, 95], [145, 95], [145, 145], [95, 145]]}
                ],
            }
        )
    )
    suite = tmp_path / "suite"
    made = vtwin(
        "twin", "suite", "--net", str(net), "--cameras-file", str(site_file), "--out", str(suite),
        "--scenarios", "2", "--duration", "8", "--fps", "10", "--no-video", "--seed", "3",
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    site = SiteConfig.load(suite / "site.yaml")
    assert site.site == "elm-street"
    assert [c.id for c in site.cameras] == ["north-pole"]
    assert [z.id for z in site.zones] == ["junction"]
    assert site.cameras[0].source == "north-pole.mp4"  # the twin renders the camera
    built = vtwin(
        "paths", "build", "--site", str(suite / "site.yaml"), "--out", str(suite / "paths.json")
    )
    assert built.returncode == 0, built.stderr
    assert len(PathMap.load(suite / "paths.json")) > 0
    res = vtwin("eval", str(suite), "--from", "truth", "--method", "ours", "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["scenarios"] == 2 and out["collisions"] >= 1
    assert out["mota"] > 0.5
