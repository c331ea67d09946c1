"""The peer trackers behind our tracker's interface: stable ids and the right velocities on
two cars driving past each other (skipped where the peers are not installed)."""

from __future__ import annotations

import numpy as np
import pytest

from vtwin.common.peers import PEERS, VelocityEstimate, make_peer
from vtwin.common.tracking import TrackerConfig


def test_the_velocity_estimate_is_the_slope_over_the_window() -> None:
    v = VelocityEstimate(window_s=0.5)
    ids = np.array([7])
    for k in range(20):
        t = k * 0.05
        got = v.update(t, ids, np.array([[2.0 + 10.0 * t, -3.0 * t]]))
    np.testing.assert_allclose(got, [[10.0, -3.0]], atol=1e-9)
    # A track that disappears is forgotten; a new one has no velocity yet.
    assert v.update(1.0, np.array([8]), np.array([[0.0, 0.0]])).tolist() == [[0.0, 0.0]]


@pytest.mark.parametrize("name", PEERS)
def test_a_peer_tracks_two_passing_cars_with_stable_ids(name: str) -> None:
    pytest.importorskip("norfair" if name == "norfair" else "trackers")
    fps = 20.0
    peer = make_peer(name, fps, TrackerConfig(d_trk=3.0, max_missed_s=0.5, min_hits=3))
    seen: dict[int, list[tuple[float, float]]] = {}
    last = None
    for k in range(60):
        t = k / fps
        cars = np.array([[-30.0 + 12.0 * t, 0.0], [30.0 - 8.0 * t, 3.5]])
        snap = peer.update(t, cars)
        for i, xy in zip(snap.ids.tolist(), snap.xy, strict=True):
            seen.setdefault(i, []).append((float(xy[0]), float(xy[1])))
        last = snap
    assert len(seen) == 2, f"{name}: ids {sorted(seen)} for two cars"
    assert last is not None and len(last.ids) == 2
    order = np.argsort(last.xy[:, 1])
    np.testing.assert_allclose(last.velocity[order], [[12.0, 0.0], [-8.0, 0.0]], atol=0.5)
    assert (last.last_hit == 59 / fps).all() and (last.det >= 0).all()


def test_an_unknown_peer_is_named() -> None:
    with pytest.raises(ValueError, match="unknown peer tracker 'sort'"):
        make_peer("sort", 20.0)
