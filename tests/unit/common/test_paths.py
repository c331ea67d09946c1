from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from vtwin.common.paths import PathMap, PathMapError, RoutePath, build_path
from vtwin.twin.synthetic import crossroads, traversals

ROUTES = {r.id: r for r in crossroads()}


def _deviation(built: RoutePath, truth: RoutePath) -> np.ndarray:
    return cKDTree(truth.points).query(built.points)[0]


@pytest.mark.parametrize("route", ["S_straight", "N_left", "E_right"])
def test_build_path_recovers_the_route_from_noisy_varied_runs(route: str) -> None:
    """Runs differ in speed, sampling rate, lateral offset, coverage and noise (Alg. 1)."""
    truth = ROUTES[route]
    runs = traversals(truth, 6, np.random.default_rng(3), noise_m=0.2, offset_m=0.4)
    built = build_path(route, runs, spacing=0.25)
    dev = _deviation(built, truth)
    # Lateral offsets are up to 0.4 m per run; near the ends only one or two runs overlap.
    assert np.median(dev) < 0.2
    assert np.percentile(dev, 95) < 0.35
    assert dev.max() < 0.6
    # Even spacing, driving order kept, and the union of the runs' coverage.
    steps = np.diff(built.arc)
    assert np.all(steps <= 0.25 + 1e-9)
    assert np.all(steps > 0.2)
    start_err = np.hypot(*(built.points[0] - truth.points[0]))
    assert start_err < 0.1 * truth.length + 1.0
    assert built.length > 0.8 * truth.length
    assert np.dot(built.points[-1] - built.points[0], truth.points[-1] - truth.points[0]) > 0


def test_build_path_averages_out_lateral_offsets() -> None:
    """Two runs offset 1 m either side of the lane centre fuse onto the centre."""
    truth = ROUTES["S_straight"]
    s = np.arange(0.0, truth.length, 0.5)
    tan = truth.tangent(s)
    normal = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
    runs = [truth.at(s) + normal, (truth.at(s) - normal)[::2]]
    built = build_path("S_straight", runs, smooth_m=0.5)
    assert np.percentile(_deviation(built, truth), 90) < 0.1


def test_build_path_rejects_empty_input() -> None:
    with pytest.raises(ValueError, match="no traversal"):
        build_path("x", [np.zeros((1, 2))])


def test_paths_file_round_trip(tmp_path: Path) -> None:
    pmap = PathMap(list(ROUTES.values()))
    file = tmp_path / "paths.json"
    pmap.save(file)
    back = PathMap.load(file)
    assert back.ids == pmap.ids
    for a, b in zip(back.paths, pmap.paths, strict=True):
        np.testing.assert_allclose(a.points, b.points, atol=1e-4)


GOOD = {
    "format": "vtwin-paths",
    "version": 1,
    "spacing": 0.25,
    "paths": [{"id": "a", "points": [[0, 0], [1, 0]]}],
}


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("{not json", "not valid JSON"),
        ("[]", "top level must be an object"),
        (json.dumps({**GOOD, "format": "other"}), "'format'"),
        (json.dumps({**GOOD, "version": 9}), "unsupported 'version' 9"),
        (json.dumps({**GOOD, "extra": 1}), "unknown keys ['extra']"),
        (json.dumps({**GOOD, "spacing": -1}), "'spacing'"),
        (json.dumps({**GOOD, "paths": {}}), "'paths' must be a list"),
        (json.dumps({**GOOD, "paths": [{"id": "a"}]}), "paths[0] must be an object"),
        (json.dumps({**GOOD, "paths": [{"id": "", "points": [[0, 0], [1, 1]]}]}), "paths[0].id"),
        (json.dumps({**GOOD, "paths": [{"id": "a", "points": [[0, 0]]}]}), "needs >= 2 points"),
        (json.dumps({**GOOD, "paths": [{"id": "a", "points": [[0, 0], [0, 0]]}]}), "repeated"),
        (json.dumps({**GOOD, "paths": [{"id": "a", "points": [[0, 0], ["x", 1]]}]}), "paths[0]"),
        (json.dumps({**GOOD, "paths": [{"id": "a", "points": [[0, 0, 1], [1, 1, 1]]}]}), "shape"),
        (json.dumps({**GOOD, "paths": GOOD["paths"] * 2}), "duplicate path ids"),
    ],
)
def test_malformed_paths_file_names_file_and_problem(
    tmp_path: Path, text: str, problem: str
) -> None:
    file = tmp_path / "bad.json"
    file.write_text(text)
    with pytest.raises(PathMapError) as err:
        PathMap.load(file)
    assert str(file) in str(err.value)
    assert problem in str(err.value)


def test_missing_paths_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(PathMapError, match="cannot read paths file"):
        PathMap.load(tmp_path / "nope.json")


PMAP = PathMap(list(ROUTES.values()))


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-70, 70), st.floats(-70, 70)), min_size=1, max_size=30),
    st.floats(0.2, 6.0),
)
def test_association_returns_exactly_the_paths_within_d_path(pts: list, d_path: float) -> None:
    """Only (and all) paths whose nearest point is within D_path, with that nearest point."""
    c = np.asarray(pts, dtype=float)
    assoc = PMAP.associate(c, d_path)
    assert np.all(assoc.dist <= d_path)
    got = set(zip(assoc.det.tolist(), assoc.path.tolist(), strict=True))
    want = set()
    for k, path in enumerate(PMAP.paths):
        d = np.hypot(*(c[:, None, :] - path.points[None, :, :]).transpose(2, 0, 1)).min(axis=1)
        want |= {(int(i), k) for i in np.flatnonzero(d <= d_path)}
    # Points exactly at the radius may go either way in floating point; nothing else may differ.
    for det, k in got ^ want:
        d = np.hypot(*(PMAP.paths[k].points - c[det]).T).min()
        assert abs(d - d_path) < 1e-9
    for det, k, idx, dist in zip(assoc.det, assoc.path, assoc.index, assoc.dist, strict=True):
        np.testing.assert_allclose(np.hypot(*(PMAP.paths[k].points[idx] - c[det])), dist)


def test_arc_of_extends_past_the_ends() -> None:
    p = RoutePath("x", np.array([[0.0, 0.0], [10.0, 0.0]]))
    assert p.arc_of(np.array([-3.0, 0.5])) == pytest.approx(-3.0)
    assert p.arc_of(np.array([12.0, 0.0])) == pytest.approx(12.0)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.integers(0, len(ROUTES) - 1), min_size=0, max_size=12), st.integers(0, 2**31 - 1)
)
def test_positions_on_many_paths_at_once_are_each_paths_own(rows: list[int], seed: int) -> None:
    """One interpolation over every path gives what each path's ``at`` gives, before its start,
    along it and past its end."""
    pm = PathMap(list(ROUTES.values()))
    rng = np.random.default_rng(seed)
    lengths = np.array([pm.paths[r].length for r in rows]).reshape(-1, 1)
    s = rng.uniform(-0.2, 1.2, (len(rows), 9)) * lengths
    got = pm.positions(rows, s)
    assert got.shape == (len(rows), 9, 2)
    for k, r in enumerate(rows):
        np.testing.assert_allclose(got[k], pm.paths[r].at(s[k]), atol=1e-9)
