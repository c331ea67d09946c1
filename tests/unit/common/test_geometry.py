from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from vtwin.common.geometry import (
    PinholeCamera,
    apply_homography,
    box_ground_points,
    boxes_cut_at_bottom,
    boxes_truncated,
    camera_centre,
    cumulative_arc_length,
    cut_box_ground_rays,
    fit_homography,
    point_at_arc,
    resample_polyline,
)

coords = st.floats(-500, 500, allow_nan=False, allow_infinity=False)
polylines = arrays(np.float64, st.tuples(st.integers(2, 12), st.just(2)), elements=coords)


@settings(max_examples=150, deadline=None)
@given(polylines, st.floats(0.05, 5.0))
def test_resampled_paths_keep_endpoints_and_even_spacing(pts: np.ndarray, spacing: float) -> None:
    """Resampled paths keep their endpoints and are evenly spaced by arc length."""
    arc = cumulative_arc_length(pts)
    if arc[-1] == 0:
        with pytest.raises(ValueError):
            resample_polyline(pts, spacing)
        return
    out = resample_polyline(pts, spacing)
    np.testing.assert_allclose(out[0], pts[0])
    np.testing.assert_allclose(out[-1], pts[-1])
    step = arc[-1] / (len(out) - 1)
    assert step <= spacing * (1 + 1e-9)
    chords = np.hypot(*np.diff(out, axis=0).T)
    # A chord never exceeds the arc it spans; the arc steps are equal by construction.
    assert np.all(chords <= step * (1 + 1e-6) + 1e-9)
    # Total length is preserved up to the corners the resampling cuts.
    assert cumulative_arc_length(out)[-1] <= arc[-1] * (1 + 1e-9) + 1e-9


def test_straight_line_resamples_to_equal_chords() -> None:
    out = resample_polyline([[0.0, 0.0], [10.0, 0.0]], 0.3)
    chords = np.hypot(*np.diff(out, axis=0).T)
    np.testing.assert_allclose(chords, chords[0])
    assert len(out) == 35  # ceil(10 / 0.3) segments


def test_point_at_arc_extrapolates_past_the_ends() -> None:
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    arc = cumulative_arc_length(pts)
    got = point_at_arc(pts, arc, [-1.0, 0.5, 1.5, 3.0])
    np.testing.assert_allclose(got, [[-1, 0], [0.5, 0], [1, 0.5], [1, 2]])


@pytest.mark.parametrize(
    ("points", "spacing", "match"),
    [
        ([[0, 0], [1, 1]], 0.0, "spacing"),
        ([[0, 0]], 0.5, "at least 2"),
        ([[0, 0, 0], [1, 1, 1]], 0.5, r"shape \(N, 2\)"),
        ([[0, 0], [np.nan, 1]], 0.5, "finite"),
        ([[1, 1], [1, 1]], 0.5, "coincide"),
    ],
)
def test_resample_rejects_bad_arguments(points: list, spacing: float, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        resample_polyline(np.asarray(points, dtype=float), spacing)


CAMERA = PinholeCamera(
    fx=900, fy=900, cx=640, cy=360, position=(-20.0, -25.0, 12.0), yaw_deg=45, pitch_deg=30
)


def test_homography_round_trip_on_the_ground() -> None:
    """world -> image -> world within 5 cm on the ground (here: to numerical precision)."""
    rng = np.random.default_rng(0)
    world = rng.uniform([-10, -10], [10, 10], (200, 2))
    px = apply_homography(CAMERA.world_to_image(), world)
    back = apply_homography(CAMERA.image_to_world(), px)
    assert np.max(np.hypot(*(back - world).T)) < 0.05
    np.testing.assert_allclose(back, world, atol=1e-6)


def test_homography_matches_full_projection() -> None:
    world = np.array([[0.0, 0.0], [5.0, 3.0], [-4.0, 8.0]])
    uv, front = CAMERA.project(np.column_stack([world, np.zeros(3)]))
    assert front.all()
    np.testing.assert_allclose(apply_homography(CAMERA.world_to_image(), world), uv, atol=1e-6)


def test_camera_looks_where_its_yaw_and_pitch_say() -> None:
    """The ground point straight along the optical axis lands on the principal point."""
    h, d = CAMERA.position[2], CAMERA.position[2] / np.tan(np.radians(CAMERA.pitch_deg))
    yaw = np.radians(CAMERA.yaw_deg)
    target = [CAMERA.position[0] + d * np.cos(yaw), CAMERA.position[1] + d * np.sin(yaw), 0.0]
    uv, front = CAMERA.project(np.array([target]))
    assert front[0] and h > 0
    np.testing.assert_allclose(uv[0], [CAMERA.cx, CAMERA.cy], atol=1e-6)


def test_fit_homography_recovers_a_known_one() -> None:
    h = CAMERA.world_to_image()
    src = np.array([[0, 0], [10, 0], [10, 10], [0, 10], [5, 2]], dtype=float)
    fitted = fit_homography(src, apply_homography(h, src))
    np.testing.assert_allclose(fitted, h, rtol=1e-6, atol=1e-6)


def test_box_ground_point_lands_on_the_vehicle_centre_for_a_flat_box() -> None:
    """On the image's central column "up the image" is straight away from the camera, so a
    flat box's bottom centre moved depth_m lands on the vehicle centre."""
    near_edge = apply_homography(CAMERA.image_to_world(), [[CAMERA.cx, 500.0]])[0]
    cam_xy = np.array(CAMERA.position[:2])
    ray = (near_edge - cam_xy) / np.hypot(*(near_edge - cam_xy))
    box = np.array([[CAMERA.cx - 10, 470.0, CAMERA.cx + 10, 500.0]])
    got = box_ground_points(box, CAMERA.image_to_world(), depth_m=2.0)
    np.testing.assert_allclose(got[0], near_edge + 2.0 * ray, atol=1e-6)


def test_truncated_boxes_are_flagged() -> None:
    boxes = np.array([[0, 10, 50, 60], [10, 10, 50, 60], [10, 10, 50, 720], [600, 5, 1280, 40]])
    assert boxes_truncated(boxes, 1280, 720).tolist() == [True, False, True, True]


def _vehicle_box(cam: PinholeCamera, centre: np.ndarray, heading: float) -> np.ndarray:
    """The image box of a 4.5 x 1.8 x 1.5 m car at ``centre``, heading ``heading`` rad."""
    fwd = np.array([np.cos(heading), np.sin(heading)])
    side = np.array([-fwd[1], fwd[0]])
    corners = [
        (*(centre + a * 2.25 * fwd + b * 0.9 * side), z)
        for a in (-1, 1)
        for b in (-1, 1)
        for z in (0.0, 1.5)
    ]
    uv, front = cam.project(np.array(corners))
    assert front.all()
    return np.array([*uv.min(axis=0), *uv.max(axis=0)])


def test_the_bottom_cut_box_of_a_car_coming_into_view_is_placed_on_the_car() -> None:
    """A car half below the image bottom: the bottom edge alone puts it metres too far; its
    top edge, at a car's roof height, puts it within half a metre of where it is."""
    h = CAMERA.image_to_world()
    bottom = apply_homography(h, [[CAMERA.cx, CAMERA.height - 1.0]])[0]
    ray = (bottom - CAMERA.position[:2]) / np.hypot(*(bottom - CAMERA.position[:2]))
    for heading in (np.arctan2(ray[1], ray[0]), np.arctan2(ray[1], ray[0]) + 0.5):
        centre = bottom - 1.0 * ray  # its near half below the border
        box = _vehicle_box(CAMERA, centre, heading)
        assert box[3] > CAMERA.height
        box[3] = CAMERA.height
        assert boxes_cut_at_bottom(box[None], CAMERA.width, CAMERA.height).tolist() == [True]
        naive = box_ground_points(box[None], h, depth_m=2.0)[0]
        got, got_ray = cut_box_ground_rays(box[None], h, CAMERA.position, 2.0, 1.5)
        assert np.hypot(*(naive - centre)) > 2.0
        assert np.hypot(*(got[0] - centre)) < 0.5
        np.testing.assert_allclose(np.hypot(*got_ray[0]), 1.0)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 0.4), st.floats(0.0, 600.0), st.floats(10.0, 700.0))
def test_a_cut_box_is_never_placed_beyond_what_its_bottom_edge_allows(
    x1: float, dx: float, top: float
) -> None:
    """The vehicle's foot lies below the image bottom, so its centre is at most ``depth_m``
    beyond the bottom edge's ground point, whatever the top edge says."""
    h = CAMERA.image_to_world()
    box = np.array([[x1 * 1280 + 10, top, x1 * 1280 + 20 + dx, CAMERA.height]])
    got, ray = cut_box_ground_rays(box, h, CAMERA.position, 2.0, 1.5)
    bound = box_ground_points(box, h, depth_m=2.0)
    off = (got - bound)[0]
    assert float(off @ ray[0]) <= 1e-9  # nearer the camera, or at the bound
    assert abs(off[0] * ray[0, 1] - off[1] * ray[0, 0]) < 1e-9  # on the bottom centre's ray


def test_a_roof_above_the_camera_is_refused() -> None:
    with pytest.raises(ValueError, match="roof_m"):
        cut_box_ground_rays([[600, 400, 700, 720]], CAMERA.image_to_world(), (0, 0, 1.0), 2.0, 1.5)


@settings(max_examples=150, deadline=None)
@given(
    st.floats(-200, 200),
    st.floats(-200, 200),
    st.floats(3.0, 60.0),
    st.floats(0, 360),
    st.floats(15.0, 80.0),
    st.floats(-5.0, 5.0),
    st.floats(300.0, 2000.0),
)
def test_a_camera_centre_is_recovered_from_its_ground_homography(
    x: float, y: float, z: float, yaw: float, pitch: float, roll: float, f: float
) -> None:
    """Square pixels and the principal point at the image centre: the homography alone gives
    where the camera is."""
    cam = PinholeCamera(
        fx=f,
        fy=f,
        cx=640,
        cy=360,
        position=(x, y, z),
        yaw_deg=yaw,
        pitch_deg=pitch,
        roll_deg=roll,
    )
    got = camera_centre(cam.image_to_world(), 1280, 720)
    assert got is not None
    np.testing.assert_allclose(got, (x, y, z), atol=1e-4 * max(1.0, abs(x), abs(y), z))


def test_no_camera_centre_from_a_view_straight_down_or_a_mirrored_ground() -> None:
    """Looking straight down, any focal length fits the homography, so no height does; a
    homography that mirrors the ground is no camera's."""
    down = PinholeCamera(
        fx=800, fy=800, cx=640, cy=360, position=(0, 0, 20), yaw_deg=90, pitch_deg=90
    )
    assert camera_centre(down.image_to_world(), 1280, 720) is None
    mirror = np.diag([-1.0, 1.0, 1.0]) @ CAMERA.image_to_world()
    assert camera_centre(mirror, 1280, 720) is None
