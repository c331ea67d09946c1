from __future__ import annotations

import itertools
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtwin.common.fusion import CameraView, FusionConfig, ground_observations, merge_observations
from vtwin.common.geometry import PinholeCamera, apply_homography

EAST, NORTH = [1.0, 0.0], [0.0, 1.0]


def test_points_of_different_cameras_merge_and_of_one_camera_do_not() -> None:
    pts = [[0, 0], [0.6, 0], [10, 10], [10.4, 10], [0.2, 0.2]]
    merged, label = merge_observations(pts, [0, 1, 0, 0, 2], [NORTH] * 5)
    assert label[0] == label[1] == label[4]
    assert label[2] != label[3]  # one camera sees two vehicles there
    np.testing.assert_allclose(merged[label[0]], [0.8 / 3, 0.2 / 3])  # equal errors: the mean
    assert len(merged) == 3


def test_a_vehicle_seen_from_two_sides_is_one_though_its_points_lie_metres_apart() -> None:
    """Camera 0 looks east, camera 1 north; each places the car at (0, 0) 2 m too deep along
    its own ray. 2.8 m apart, the points are one vehicle, and the fused point takes each
    camera's accuracy across its ray: far nearer the car than their mean."""
    merged, label = merge_observations([[2.0, 0.0], [0.0, 2.0]], [0, 1], [EAST, NORTH])
    assert label[0] == label[1]
    info_along, info_across = 1 / 1.0**2, 1 / 0.4**2
    want = 2.0 * info_along / (info_along + info_across)
    np.testing.assert_allclose(merged[0], [want, want])
    assert np.hypot(*merged[0]) < 0.4


def test_two_cars_side_by_side_stay_two() -> None:
    """Two cameras looking north, each seeing one of two cars 3 m apart across the rays (the
    other hidden): across the rays points err by 0.4 m, so they are not one vehicle."""
    merged, label = merge_observations([[0.0, 0.0], [3.0, 0.5]], [0, 1], [NORTH, NORTH])
    assert len(merged) == 2 and label[0] != label[1]


def test_a_point_with_its_own_larger_error_merges_further_and_weighs_less() -> None:
    """Two cameras looking north, 2.2 m apart across the rays: two points of whole boxes (0.4 m
    across each) are two vehicles, but a point of a box the bottom border cuts (0.8 m across)
    and a whole box's are one, and the fused point lies nearer the whole box's."""
    pts, rays = [[0.0, 0.0], [2.2, 0.0]], [NORTH, NORTH]
    _, label = merge_observations(pts, [0, 1], rays)
    assert label[0] != label[1]
    errors = [[0.8, 0.8], [1.0, 0.4]]
    merged, label = merge_observations(pts, [0, 1], rays, errors=errors)
    assert label[0] == label[1]
    want = 2.2 * (1 / 0.4**2) / (1 / 0.4**2 + 1 / 0.8**2)
    np.testing.assert_allclose(merged[0], [want, 0.0])


def test_two_cars_side_by_side_seen_by_both_cameras_pair_each_with_its_own() -> None:
    """Both cameras see both cars 3 m apart: each point joins the other camera's point of the
    same car, not a chain of all four (which holds each camera twice)."""
    pts = [[0.0, 0.0], [3.0, 0.0], [0.3, 1.2], [3.2, 1.5]]
    merged, label = merge_observations(pts, [0, 0, 1, 1], [NORTH, NORTH, EAST, EAST])
    assert len(merged) == 2
    assert label[0] == label[2] and label[1] == label[3]


def test_seventy_cameras_on_one_vehicle_make_one_point() -> None:
    """More cameras than one word of the camera sets holds (64): two cars queued 4 m apart,
    within the gate along the rays, each seen by all 70 cameras, are two points, each camera
    once in each."""
    rng = np.random.default_rng(3)
    cars = np.array([[0.0, 0.0], [0.0, 4.0]])
    p = np.vstack([cars + rng.normal(0, 0.3, cars.shape) for _ in range(70)])
    cam = np.repeat(np.arange(70), 2)
    merged, label = merge_observations(p, cam, [NORTH] * len(p))
    assert len(merged) == 2
    assert np.array_equal(label, np.tile([0, 1], 70))
    np.testing.assert_allclose(merged, cars, atol=0.15)


def _partition(label: np.ndarray, index: np.ndarray) -> set[frozenset[int]]:
    return {frozenset(int(i) for i in index[label == g]) for g in np.unique(label)}


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 40), st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_groups_hold_each_camera_once_are_joined_within_the_gate_and_ignore_order(
    n: int, cameras: int, seed: int
) -> None:
    """Crowded scenes: no group holds one camera twice; each group is connected by pairs of
    different cameras within the gate; a point with no such pair is alone; the same groups
    whatever the order of the points."""
    cfg = FusionConfig()
    rng = np.random.default_rng(seed)
    p = rng.uniform(0.0, 12.0, (n, 2))
    cam = rng.integers(0, cameras, n)
    angle = rng.uniform(0, 2 * np.pi, n)
    rays = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    merged, label = merge_observations(p, cam, rays, cfg)
    cov = cfg.covariances(rays)
    within = np.zeros((n, n), dtype=bool)
    for i, j in itertools.combinations(range(n), 2):
        d = p[i] - p[j]
        within[i, j] = within[j, i] = (
            cam[i] != cam[j] and d @ np.linalg.solve(cov[i] + cov[j], d) <= cfg.gate**2
        )
    for g in np.unique(label):
        members = np.flatnonzero(label == g)
        assert len(set(cam[members])) == len(members)
        reached, todo = {int(members[0])}, [int(members[0])]
        while todo:
            k = todo.pop()
            for m in members[within[k, members]]:
                if int(m) not in reached:
                    reached.add(int(m))
                    todo.append(int(m))
        assert reached == set(members.tolist())
        if len(members) == 1:
            assert np.allclose(merged[g], p[members[0]])
    lonely = ~within.any(axis=1)
    assert all(np.sum(label == label[k]) == 1 for k in np.flatnonzero(lonely))
    order = rng.permutation(n)
    _, label2 = merge_observations(p[order], cam[order], rays[order], cfg)
    assert _partition(label2, order) == _partition(label, np.arange(n))


def _merge_one_by_one(p: np.ndarray, cam: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """The merge as its docstring says it, in plain Python: every pair of different cameras
    within the gate, closest first (ties in index order), joined unless that puts one camera
    twice in a group; per point, the lowest point of its group."""
    cfg = FusionConfig()
    cov = cfg.covariances(rays)
    pairs = []
    for i, j in itertools.combinations(range(len(p)), 2):
        d = p[i] - p[j]
        d2 = float(d @ np.linalg.solve(cov[i] + cov[j], d))
        if cam[i] != cam[j] and d2 <= cfg.gate**2:
            pairs.append((d2, i, j))
    group = {k: {k} for k in range(len(p))}
    for _, i, j in sorted(pairs):
        a, b = group[i], group[j]
        if a is b or {int(cam[k]) for k in a} & {int(cam[k]) for k in b}:
            continue
        joined = a | b
        for k in joined:
            group[k] = joined
    return np.array([min(group[k]) for k in range(len(p))])


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 30), st.integers(1, 5), st.floats(2.0, 12.0), st.integers(0, 2**31 - 1))
def test_merge_joins_as_the_one_by_one_closest_first_order_does(
    n: int, cameras: int, extent: float, seed: int
) -> None:
    """The joins made in rounds give the groups the closest-first order gives one join at a
    time, in crowded scenes where groups would hold one camera twice."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0.0, extent, (n, 2))
    cam = rng.integers(0, cameras, n)
    angle = rng.uniform(0, 2 * np.pi, n)
    rays = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    _, label = merge_observations(p, cam, rays)
    want = _merge_one_by_one(p, cam, rays)
    assert _partition(label, np.arange(n)) == _partition(want, np.arange(n))


def test_merge_rejects_mismatched_inputs() -> None:
    with pytest.raises(ValueError, match="cameras has 1 entries"):
        merge_observations([[0, 0], [1, 1]], [0], [NORTH, NORTH])
    with pytest.raises(ValueError, match="rays 1"):
        merge_observations([[0, 0], [1, 1]], [0, 1], [NORTH])


@pytest.mark.parametrize(
    "field",
    [
        "along_m",
        "across_m",
        "gate",
        "depth_m",
        "min_box_px",
        "roof_m",
        "cut_along_m",
        "cut_across_m",
    ],
)
def test_fusion_config_rejects_impossible_values(field: str) -> None:
    with pytest.raises(ValueError, match=field):
        FusionConfig(**{field: -1.0})
    with pytest.raises(ValueError, match=r"class_depth_m\['bus'\]"):
        FusionConfig(class_depth_m=(("bus", -1.0),))


SMALL_CAMERA = PinholeCamera(
    fx=800, fy=800, cx=320, cy=240, position=(0, -20, 10), yaw_deg=90, pitch_deg=30, width=640,
    height=480,
)  # fmt: skip


def test_ground_observations_drop_truncated_boxes_and_name_cameras() -> None:
    cam = SMALL_CAMERA
    view = CameraView("c1", cam.image_to_world(), 640, 480)
    px = apply_homography(cam.world_to_image(), [[0.0, 0.0]])[0]
    good = [px[0] - 20, px[1] - 40, px[0] + 20, px[1]]
    cut = [0.0, 100.0, 30.0, 150.0]
    pts, seen = ground_observations(
        [view, view], [np.array([good, cut]), np.array([good])], FusionConfig(depth_m=0.0)
    )
    assert len(pts) == 1  # the truncated box is gone; the two views merged
    assert seen == [("c1",)]
    np.testing.assert_allclose(pts[0], [0.0, 0.0], atol=1e-6)


def test_a_box_cut_by_the_bottom_border_alone_is_kept_where_the_camera_is_known() -> None:
    """A vehicle coming into view at the bottom: its box is placed from its top edge when the
    view knows its camera's centre (and dropped, as before, when it does not or roof_m is
    0); a box the side border also cuts is dropped either way."""
    cam = SMALL_CAMERA
    h = cam.image_to_world()
    low = [300.0, 380.0, 360.0, 480.0]
    corner = [600.0, 400.0, 640.0, 480.0]
    known = CameraView("c1", h, 640, 480, cam.position)
    pts, seen = ground_observations([known], [np.array([low, corner])])
    assert len(pts) == 1 and seen == [("c1",)]
    want = apply_homography(h, [[330.0, 480.0]])[0]  # the bottom edge's ground point
    assert pts[0][1] < want[1] + 2.0  # never beyond it by more than the depth
    for view, cfg in ((CameraView("c1", h, 640, 480), None), (known, FusionConfig(roof_m=0.0))):
        pts, seen = ground_observations([view], [np.array([low, corner])], cfg)
        assert len(pts) == 0 and seen == []


def test_a_bus_is_placed_further_from_its_box_than_a_car_where_its_class_is_named() -> None:
    """The same box, class 5: with the detector's class names a bus's centre lies
    ``class_depth_m['bus']`` beyond the box's bottom centre, a car's ``depth_m``; without
    names, or for a class the table does not have, every box is a car's depth."""
    cam = SMALL_CAMERA
    view = CameraView("c1", cam.image_to_world(), 640, 480)
    px = apply_homography(cam.world_to_image(), [[0.0, 0.0]])[0]
    box = np.array([[px[0] - 20, px[1] - 40, px[0] + 20, px[1], 0.9, 5.0]])
    cfg = FusionConfig()
    foot = ground_observations([view], [box], FusionConfig(depth_m=0.0))[0][0]

    def away(names: dict[int, str] | None) -> float:
        pts, _ = ground_observations([view], [box], cfg, [names])
        return float(np.hypot(*(pts[0] - foot)))

    assert away({5: "bus"}) == pytest.approx(dict(cfg.class_depth_m)["bus"])
    assert away({5: "truck"}) == pytest.approx(cfg.depth_m)
    assert away(None) == pytest.approx(cfg.depth_m)
    assert away({2: "bus"}) == pytest.approx(cfg.depth_m)  # another class is the bus
    assert cfg.roofs(box, {5: "bus"}).tolist() == [dict(cfg.class_roof_m)["bus"]]
    # Settings travel to worker processes and may key a cache: picklable and hashable.
    assert pickle.loads(pickle.dumps(cfg)) == cfg and hash(cfg) == hash(FusionConfig())
