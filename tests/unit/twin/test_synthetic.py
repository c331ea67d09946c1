from __future__ import annotations

import numpy as np

from vtwin.twin.synthetic import ScriptedVehicle, closest_approach, crossroads, simulate


def test_crossroads_routes_start_and_end_on_their_arms() -> None:
    routes = {r.id: r for r in crossroads(arm=60.0, lane=1.75)}
    assert len(routes) == 12
    s = routes["S_straight"]
    np.testing.assert_allclose(s.points[0], [1.75, -60.0])  # right-hand lane, heading north
    np.testing.assert_allclose(s.points[-1], [1.75, 60.0])
    left = routes["S_left"]
    np.testing.assert_allclose(left.points[-1], [-60.0, 1.75])  # exits west


def test_straight_and_opposing_left_turn_cross() -> None:
    routes = {r.id: r for r in crossroads()}
    _, _, d = closest_approach(routes["S_straight"], routes["N_left"])
    assert d < 0.2


def test_simulation_is_deterministic_by_seed() -> None:
    routes = crossroads()
    veh = [ScriptedVehicle(1, "S_straight", 0.0, 10.0), ScriptedVehicle(2, "E_left", 1.0, 8.0)]
    a = simulate(routes, veh, 3.0, 20.0, np.random.default_rng(4), miss_rate=0.2, false_rate=0.3)
    b = simulate(routes, veh, 3.0, 20.0, np.random.default_rng(4), miss_rate=0.2, false_rate=0.3)
    assert len(a) == 60
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa.centroids, fb.centroids)
        np.testing.assert_array_equal(fa.truth, fb.truth)
