"""The twin's crash kinds, each as a collision and as its near miss, among imperfect drivers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vtwin.twin.suite import SuiteOptions, generate_suite
from vtwin.twin.truth import ScenarioTruth

pytestmark = [pytest.mark.integration, pytest.mark.slow]

MIX = (("rear-end", 1.0), ("red-light", 1.0), ("failure-to-yield", 1.0), ("merge", 1.0))


@pytest.fixture(scope="module")
def kinds_suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("kinds")
    generate_suite(_options(out))
    return out


def _options(out: Path) -> SuiteOptions:
    return SuiteOptions(
        out=out, scenarios=8, seed=4, duration=12.0, fps=10.0, width=640, height=360,
        video=False, progress=False, mix=MIX,
    )  # fmt: skip


def test_every_kind_comes_as_a_collision_and_as_a_near_miss(kinds_suite: Path) -> None:
    manifest = json.loads((kinds_suite / "manifest.json").read_text())
    got = {(s["conflict"]["kind"], s["label"]) for s in manifest["scenarios"]}
    assert got == {(k, label) for k, _ in MIX for label in ("collision", "safe")}
    assert manifest["drivers"] == "varied"
    for sc in manifest["scenarios"]:
        c = sc["conflict"]
        pair = [x for x in sc["collisions"] if set(x["ids"]) == {"s0", "s1"}]
        if sc["label"] == "collision":
            # Confirmed by footprint overlap, labelled with its kind; the other had the way.
            assert pair and pair[0]["kind"] == c["kind"], sc
            assert c["min_ttc_s"] == 0.0
        else:
            assert not sc["collisions"], sc  # no footprint overlap at all
            if c["kind"] == "rear-end":
                assert c["offender_max_decel"] >= 4.0, c  # a late, hard stop
            else:
                assert c["pet_s"] is not None and c["pet_s"] <= 2.5, c
        assert c["offender"] == "s0" and c["right_of_way"] == "s1", c
        if c["kind"] == "red-light":
            assert c["signals"]["s0"] == "r" and c["signals"]["s1"] in ("G", "g"), c


def test_signal_states_are_in_the_truth(kinds_suite: Path) -> None:
    """Our town's crossroads A is signalised: its state string per frame."""
    truth = ScenarioTruth.load(kinds_suite / "s000" / "truth.msgpack")
    states = truth.signals["A"]
    assert len(states) == len(truth.frame_times)
    assert {len(s) for s in states} == {9} and set("".join(states)) <= set("GgyrRY")


def test_the_same_seed_gives_the_same_manifest_and_truth(kinds_suite: Path, tmp_path: Path) -> None:
    generate_suite(_options(tmp_path))
    for name in ("manifest.json", *(f"s{k:03d}/truth.msgpack" for k in range(8))):
        assert (tmp_path / name).read_bytes() == (kinds_suite / name).read_bytes(), name


@pytest.fixture(scope="module")
def crossing_suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Regression: ``--cameras 4`` on a network with one junction stopped with "only 1
    junctions qualify for 4 cameras"; now the four go round it, one at each corner."""
    from tests.helpers import netgenerate

    tmp = tmp_path_factory.mktemp("crossing")
    net = netgenerate("crossing", tmp / "crossing.net.xml")
    out = tmp / "suite"
    generate_suite(
        SuiteOptions(
            out=out, net=net, cameras=4, scenarios=2, seed=1, duration=10.0, fps=10.0,
            video=False, progress=False,
        )
    )  # fmt: skip
    return out


def test_four_cameras_round_one_junction_give_a_site_and_a_path_map(crossing_suite: Path) -> None:
    from vtwin.common.paths import PathMap
    from vtwin.common.site import SiteConfig
    from vtwin.twin.pathbuild import suite_paths

    site = SiteConfig.load(crossing_suite / "site.yaml")
    assert len(site.cameras) == 4 and len(site.zones) == 1
    yaws = sorted(round(c.pinhole().yaw_deg) for c in site.cameras)  # type: ignore[union-attr]
    assert [b - a for a, b in zip(yaws, yaws[1:], strict=False)] == [90, 90, 90]
    pmap = suite_paths(crossing_suite, progress=False)
    assert len(PathMap.load(crossing_suite / "paths.json")) == len(pmap) >= 8  # 4 arms x turns


def test_overlapping_views_put_one_vehicle_in_one_place(crossing_suite: Path) -> None:
    """Where two or more of the four views see a vehicle, their boxes (truth, as rendered)
    project to within a metre or two of its true centre, and fusion keeps one point for it."""
    import numpy as np

    from vtwin.common.fusion import ground_observations
    from vtwin.common.geometry import box_ground_points
    from vtwin.common.pipeline import camera_views
    from vtwin.common.site import SiteConfig

    site = SiteConfig.load(crossing_suite / "site.yaml")
    views, thr = camera_views(site), site.thresholds
    truth = ScenarioTruth.load(crossing_suite / "s000" / "truth.msgpack")
    errors, one_point, several = [], 0, 0
    for k in range(0, len(truth.frame_times), 2):
        vi, pose = truth.frame(k)
        where = {int(v): pose[i, :2] for i, v in enumerate(vi)}
        boxes, by_vehicle = [], {}
        for ci, view in enumerate(views):
            bv, b = truth.boxes(k, ci)
            keep = (b[:, 4] >= 0.5) & (b[:, 3] - b[:, 1] >= thr.min_box_px)
            boxes.append(b[keep, :4])
            if keep.any():
                g = box_ground_points(b[keep, :4], view.image_to_world, thr.ground_depth_m)
                for v, p in zip(bv[keep], g, strict=True):
                    by_vehicle.setdefault(int(v), []).append(p)
        pts, _ = ground_observations(views, boxes, thr.fusion())
        for v, ps in by_vehicle.items():
            if len(ps) < 2:
                continue
            several += 1
            errors += [float(np.hypot(*(p - where[v]))) for p in ps]
            near = np.hypot(*(pts - where[v]).T) < 3.0 if len(pts) else np.zeros(0, bool)
            one_point += int(near.sum() == 1)
    assert several > 50, several
    print(f"\nviews overlap: {several} vehicle-frames seen by 2+ cameras; ground error median "
          f"{np.median(errors):.2f} m, p95 {np.percentile(errors, 95):.2f} m; one fused point "
          f"for {one_point / several:.0%}")  # fmt: skip
    assert np.median(errors) < 1.5 and np.percentile(errors, 95) < 3.0
    assert one_point / several > 0.9


def test_cameras_aimed_for_a_ground_resolution_see_no_ground_below_it(tmp_path: Path) -> None:
    """``min_px_per_m``: the top image row of every camera sees the ground at least that
    sharply (the far field, where vehicles are a few pixels long, is left out), and the zone
    centre stays in view."""
    import math

    import numpy as np

    from tests.helpers import netgenerate
    from vtwin.common.geometry import apply_homography
    from vtwin.twin.suite import build_site

    net = netgenerate("spider", tmp_path / "spider.net.xml")
    for target in (None, 6.0):
        layout = build_site(tmp_path / f"site-{target}", net, 4, 1280, 720, min_px_per_m=target)
        zones = {z.id: z for z in layout.zones}
        for cam in layout.cameras:
            model = cam.model
            top = apply_homography(model.image_to_world(), [[model.cx, 0.0]])[0]
            slant = math.dist((*top, 0.0), model.position)
            centre = apply_homography(
                np.linalg.inv(model.image_to_world()), [zones[cam.zone].center]
            )[0]
            assert 0 <= centre[1] < model.height, (cam.id, centre)
            if target is not None:
                assert model.fx / slant >= target - 1e-6, (cam.id, model.fx / slant)
            else:
                assert model.fx / slant < 6.0  # the default looks further than that
