"""``vtwin calibrate`` on the real junction's reference points and on hand-made CSV files, and a
camera given only by a homography working where a twin camera does."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import straight_path, vtwin
from tests.integration.conftest import free_endpoint, router_and_tracker
from vtwin.common.geometry import PinholeCamera, apply_homography
from vtwin.common.messages import DetectionsMessage
from vtwin.common.paths import PathMap
from vtwin.common.pipeline import FusionStage
from vtwin.common.site import CameraConfig, CameraPose, Intrinsics, SiteConfig

REAL = Path(__file__).parents[2].parent / "shared" / "real"
JUNCTION = REAL / "junction"
needs_real = pytest.mark.skipif(
    not JUNCTION.is_dir(), reason=f"the real material is not at {REAL} (see README, Real cameras)"
)


@needs_real
def test_calibrates_the_real_junction_and_writes_a_site(tmp_path: Path) -> None:
    site = tmp_path / "site.yaml"
    pic = tmp_path / "calibration.png"
    video = JUNCTION / "Testvideo_Cars-Truck_FR20_2020-01-01_00-00-00.mp4"
    out = vtwin(
        "calibrate",
        str(JUNCTION / "Testvideo_FR20.otrfpts"),
        "--image",
        str(video),
        "--camera",
        "junction",
        "--site",
        str(site),
        "--site-name",
        "junction",
        "--picture",
        str(pic),
        "--json",
    )
    report = json.loads(out.stdout)
    assert report["points"] == 5 and report["inliers"] == 5
    assert report["rms_m"] < 0.3  # the reference points fit to a few decimetres
    assert all(p["loo_m"] is not None for p in report["per_point"])
    assert report["ground"] == {"kind": "utm", "origin": [844089.0, 5673190.0], "zone": "32N"}
    loaded = SiteConfig.load(site)
    cam = loaded.camera("junction")
    assert cam.pinhole() is None and cam.image_size == [800, 600]
    assert loaded.ground is not None and loaded.ground.zone == "32N"
    # The homography maps each reference pixel near its UTM position.
    refs = json.loads((JUNCTION / "Testvideo_FR20.otrfpts").read_text())
    for p in refs.values():
        xy = apply_homography(cam.image_to_world(), [[p["x_px"], p["y_px"]]])[0]
        assert np.hypot(*(xy + [844089.0, 5673190.0] - [p["lon_utm"], p["lat_utm"]])) < 0.5
    assert pic.stat().st_size > 10_000
    # A second camera joins the same site and ground frame; the first is kept.
    csv = tmp_path / "b.csv"
    rows = [f"{p['x_px']},{p['y_px']},{p['lon_utm']},{p['lat_utm']}" for p in refs.values()]
    csv.write_text("x_px,y_px,easting,northing\n" + "\n".join(rows) + "\n")
    vtwin("calibrate", str(csv), "--camera", "b", "--site", str(site), "--zone", "32N")
    assert [c.id for c in SiteConfig.load(site).cameras] == ["junction", "b"]


@pytest.mark.parametrize(
    "text, problem",
    [
        ("x_px,y_px,x,y\n1,2,3,4\n5,6,7,8\n", "at least 4"),
        ("x_px,y_px,depth\n1,2,3\n", "need x_px, y_px and one of"),
        ("x_px,y_px,x,y\n1,2,3,four\n", "not a number"),
        ("", "no point rows"),
    ],
)
def test_bad_point_files_give_one_line_and_exit_1(tmp_path: Path, text: str, problem: str) -> None:
    f = tmp_path / "points.csv"
    f.write_text(text)
    out = vtwin("calibrate", str(f))
    assert out.returncode == 1
    assert problem in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_a_homography_only_camera_fuses_as_the_pinhole_camera_it_came_from() -> None:
    pin = PinholeCamera(900.0, 900.0, 640.0, 360.0, (-25.0, 0.0, 15.0), 0.0, 35.0)
    twin_cam = CameraConfig(
        id="c",
        image_size=[1280, 720],
        intrinsics=Intrinsics(900.0, 900.0, 640.0, 360.0),
        pose=CameraPose([-25.0, 0.0, 15.0], 0.0, 35.0),
    )
    # Calibrated from six ground points as `vtwin calibrate` would be.
    from vtwin.common.calibration import calibrate

    ground = np.array([[0.0, -5.0], [10.0, -4.0], [20.0, 6.0], [5.0, 8.0], [15.0, 0.0], [0, 3]])
    cal = calibrate(apply_homography(pin.world_to_image(), ground), ground)
    real_cam = CameraConfig(id="c", image_size=[1280, 720], homography=cal.image_to_world.tolist())
    paths = PathMap([straight_path("p", [-10, 0], [40, 0])])
    # The last box is cut by the bottom border: it is placed from the camera's centre, which a
    # homography-only camera finds in its homography.
    boxes = np.array(
        [
            [600.0, 300.0, 680.0, 360.0, 0.9, 0],
            [200.0, 400.0, 330.0, 480.0, 0.8, 0],
            [500.0, 560.0, 700.0, 720.0, 0.8, 0],
        ]
    )
    msg = DetectionsMessage(cam="c", seq=0, t=0.0, size=(1280, 720), boxes=boxes)
    pts = []
    for cam in (twin_cam, real_cam):
        stage = FusionStage(SiteConfig(site="s", cameras=[cam]), paths)
        xy, seen_by = stage.observe({"c": msg})
        assert [s for s in seen_by] == [("c",), ("c",), ("c",)]
        pts.append(xy)
    assert np.allclose(pts[0], pts[1], atol=1e-6)


@needs_real
def test_the_real_clip_end_to_end_against_otvision(tmp_path: Path) -> None:
    """Calibrated from the reference points, a COCO model, ground tracks in the site frame (and
    UTM), the annotated video, and the comparison with OpenTrafficCam's tracks."""
    site = tmp_path / "site.yaml"
    video = JUNCTION / "Testvideo_Cars-Truck_FR20_2020-01-01_00-00-00.mp4"
    out = vtwin(
        "calibrate",
        str(JUNCTION / "Testvideo_FR20.otrfpts"),
        "--image",
        str(video),
        "--camera",
        "junction",
        "--site",
        str(site),
    )
    assert out.returncode == 0, out.stderr
    model = REAL / "models" / "centernet_mb3_512_coco_ultralytics_layout.onnx"
    gpkg = video.with_suffix(".gpkg")
    res = tmp_path / "out"
    out = vtwin(
        "track",
        "--site",
        str(site),
        "--model",
        str(model),
        "--out",
        str(res),
        "--compare",
        str(gpkg),
        "--json",
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["frames"] == 60 and summary["tracks"] >= 3
    header = (res / "tracks.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["easting", "northing"]
    assert (res / "junction.mp4").stat().st_size > 100_000 and (res / "tracks.png").is_file()
    ours = summary["compare"]["their_boxes_our_rule"]
    # Measured: 6 of their 7 vehicles found by both, median 0.70 m apart, no identity switch.
    assert ours["found_by_both"] >= 5
    assert ours["median_diff_m"] < 1.2
    assert ours["id_switches"] <= 1


@pytest.mark.slow
@pytest.mark.realtime
def test_a_hand_written_one_camera_site_through_site_check_and_up(
    bus_suite: Path, tmp_path: Path
) -> None:
    """A site written by hand: one camera given by its homography only, its video as the
    source, the path map beside it, the rules of the road written in the site file (one path
    gives way to another). `vtwin site check` says what it resolves to; `vtwin up` (no
    --sources: the site's own) runs it to the end and the logger stores its warnings."""
    import shutil
    import sqlite3

    import yaml

    from vtwin.common.conflicts import path_conflicts

    twin = SiteConfig.load(bus_suite / "site.yaml")
    # The camera over the zone of the demo's collision, so that its video holds a conflict.
    manifest = json.loads((bus_suite / "manifest.json").read_text())
    zone = next(s for s in manifest["scenarios"] if s["id"] == "s001")["conflict"]["zone"]
    layout = json.loads((bus_suite / "layout.json").read_text())
    cam_id = next(c["id"] for c in layout["cameras"] if c["zone"] == zone)
    cam = twin.camera(cam_id)
    shutil.copy(bus_suite / "s001" / f"{cam_id}.mp4", tmp_path / "north.mp4")
    shutil.copy(bus_suite / "paths.json", tmp_path / "paths.json")
    doc = {
        "site": "mysite",
        "cameras": [
            {"id": "north", "source": "north.mp4", "image_size": cam.image_size,
             "homography": cam.image_to_world().tolist()}
        ],
        "zones": [{"id": "junction", "polygon": [[-200, -200], [400, -200], [400, 400],
                                                 [-200, 400]]}],
    }  # fmt: skip
    meets = path_conflicts(PathMap.load(bus_suite / "paths.json"))
    first = meets[0]
    doc["junctions"] = [
        {
            "id": "J",
            "give_way": [{"path": first.a, "to": [first.b]}],
            "stop_lines": [{"path": first.a, "s": max(0.0, first.s_a - 4.0)}],
        }
    ]
    site = tmp_path / "site.yaml"
    site.write_text(yaml.safe_dump(doc))
    res = vtwin("site", "check", str(site), "--json")
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert report["problems"] == [] and report["fps"] == 20.0  # the default: a 20 fps video
    assert report["cameras"][0]["calibration"] == "homography"
    assert report["cameras"][0]["source"] == str(tmp_path / "north.mp4")
    # Where fusion takes the camera to be, found in its homography: the twin camera's pose.
    pinhole = cam.pinhole()
    assert pinhole is not None
    assert np.allclose(report["cameras"][0]["camera_centre_m"], pinhole.position, atol=0.01)
    rules = report["paths"]
    assert rules["rules_from"] == "site file" and rules["conflicts"] == len(meets)
    assert rules["give_way"] == 1
    db = tmp_path / "log.sqlite"
    turns = tmp_path / "turns.json"
    turns.write_text(json.dumps({"format": "vtwin-turn-counts", "version": 1, "site": "mysite",
                                 "counts": {first.a: 5.0, "gone": 2.0}}))  # fmt: skip
    res = vtwin(
        "up",
        "--site",
        str(site),
        "--db",
        str(db),
        "--exit-when-done",
        "--quiet",
        "--listen",
        free_endpoint(),
        "--turn-counts",
        str(turns),
        timeout=180,
    )
    assert res.returncode == 0, res.stderr
    with sqlite3.connect(db) as con:
        zones = [z for (z,) in con.execute("select zone from collision")]
    print(f"hand-written one-camera site: {len(zones)} collision messages stored")
    assert zones and set(zones) == {"junction"}
    assert "site mysite, 1 camera(s)" in res.stdout
    # The tracker read the turns seen before (one path it no longer has), added what it saw
    # (one camera's 12 s may finish none) and kept both; a tracker started again reads them.
    seen = json.loads(turns.read_text())["counts"]
    assert seen["gone"] == 2.0 and seen[first.a] >= 5.0
    log = tmp_path / "tracker.log"
    with router_and_tracker(site, log, "--turn-counts", str(turns)) as (_, tracker):
        n = round(sum(v for p, v in seen.items() if p != "gone"))
        want = (
            f"turn counts from {turns}: {n} tracks on {len(seen) - 1} paths "
            "(kept, unused: gone, not in the path map)"
        )
        deadline = time.time() + 30
        while want not in log.read_text() and time.time() < deadline and tracker.poll() is None:
            time.sleep(0.2)
        assert want in log.read_text(), log.read_text()[-2000:]
    assert json.loads(turns.read_text())["counts"] == seen  # nothing new seen, nothing lost
