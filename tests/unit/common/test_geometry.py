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
    boxes_truncated,
    cumulative_arc_length,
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
