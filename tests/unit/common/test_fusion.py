from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from vtwin.common.fusion import CameraView, ground_observations, merge_observations
from vtwin.common.geometry import PinholeCamera, apply_homography


def test_points_of_different_cameras_merge_and_of_one_camera_do_not() -> None:
    pts = [[0, 0], [0.6, 0], [10, 10], [10.4, 10], [0.2, 0.2]]
    merged, label = merge_observations(pts, [0, 1, 0, 0, 2], 1.5)
    assert label[0] == label[1] == label[4]
    assert label[2] != label[3]  # one camera sees two vehicles there
    np.testing.assert_allclose(merged[label[0]], [0.8 / 3, 0.2 / 3])
    assert len(merged) == 3


def test_a_chain_holding_one_camera_twice_is_not_merged() -> None:
    """cam0 sees two vehicles 2 m apart; cam1's point between them is within reach of both."""
    merged, label = merge_observations([[0, 0], [2, 0], [1, 0]], [0, 0, 1], 1.5)
    assert len(merged) == 3


def _merge_by_scipy(p: np.ndarray, cam: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The merge as first written, on scipy's sparse connected components, one group at a time."""
    pairs = cKDTree(p).query_pairs(radius, output_type="ndarray")
    pairs = pairs[cam[pairs[:, 0]] != cam[pairs[:, 1]]] if len(pairs) else pairs
    n = len(p)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    label = connected_components(graph, directed=False)[1].astype(np.int64)
    next_label = int(label.max()) + 1
    for g in np.unique(label):
        members = np.flatnonzero(label == g)
        if len(np.unique(cam[members])) < len(members):
            for m in members[1:]:
                label[m] = next_label
                next_label += 1
    _, label = np.unique(label, return_inverse=True)
    merged = np.zeros((int(label.max()) + 1, 2))
    np.add.at(merged, label, p)
    return merged / np.bincount(label)[:, None], label


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 40),
    st.integers(1, 6),
    st.floats(0.5, 4.0),
    st.integers(0, 2**31 - 1),
)
def test_merge_groups_as_sparse_connected_components_do(
    n: int, cameras: int, radius: float, seed: int
) -> None:
    """The same groups, labels and points, in the same order, as scipy's connected components
    (crowded scenes: chains across cameras, one camera twice in a group)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0.0, 12.0, (n, 2))
    cam = rng.integers(0, cameras, n)
    merged, label = merge_observations(p, cam, radius)
    want_merged, want_label = _merge_by_scipy(p, cam, radius)
    np.testing.assert_array_equal(label, want_label)
    np.testing.assert_allclose(merged, want_merged)


def test_merge_rejects_mismatched_inputs() -> None:
    with pytest.raises(ValueError, match="cameras has 1 entries"):
        merge_observations([[0, 0], [1, 1]], [0], 1.0)


def test_ground_observations_drop_truncated_boxes_and_name_cameras() -> None:
    cam = PinholeCamera(
        fx=800,
        fy=800,
        cx=320,
        cy=240,
        position=(0, -20, 10),
        yaw_deg=90,
        pitch_deg=30,
        width=640,
        height=480,
    )
    view = CameraView("c1", cam.image_to_world(), 640, 480)
    px = apply_homography(cam.world_to_image(), [[0.0, 0.0]])[0]
    good = [px[0] - 20, px[1] - 40, px[0] + 20, px[1]]
    cut = [0.0, 100.0, 30.0, 150.0]
    pts, seen = ground_observations(
        [view, view], [np.array([good, cut]), np.array([good])], depth_m=0.0
    )
    assert len(pts) == 1  # the truncated box is gone; the two views merged
    assert seen == [("c1",)]
    np.testing.assert_allclose(pts[0], [0.0, 0.0], atol=1e-6)
