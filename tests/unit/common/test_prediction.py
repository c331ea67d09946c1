from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.helpers import straight_path
from vtwin.common.geometry import resample_polyline
from vtwin.common.paths import PathMap, RoutePath
from vtwin.common.prediction import AssociationHistory, PredictionConfig, Predictor, travel
from vtwin.common.reference import associate_reference, build_reference_trees, predict_reference
from vtwin.twin.synthetic import crossroads

FPS = 20.0
CROSS = PathMap(crossroads())


def _run(
    pred: Predictor,
    route: RoutePath,
    speed: float,
    n_ticks: int,
    s0: float = 0.0,
    noise: float = 0.0,
    seed: int = 0,
):
    rng = np.random.default_rng(seed)
    out = None
    for k in range(n_ticks):
        t = k / FPS
        xy = route.at(s0 + speed * t)[None, :] + rng.normal(0, noise, (1, 2))
        out = pred.predict(t, [7], xy)
    return out, (n_ticks - 1) / FPS


def test_constant_speed_on_a_straight_path_is_extrapolated_in_metres_and_seconds() -> None:
    route = straight_path("r", [0, 0], [200, 0])
    pred = Predictor(PathMap([route]), PredictionConfig(horizon_s=3.0, n_future=30))
    p, t_now = _run(pred, route, 11.0, 20, noise=0.05)
    assert p.owner.tolist() == [7]
    assert p.speed[0] == pytest.approx(11.0, abs=0.3)
    truth = route.at(11.0 * (t_now + p.times))
    assert np.max(np.hypot(*(p.future[0] - truth).T)) < 1.2  # 3 s ahead, 0.3 m/s error at most


def test_hypotheses_shrink_to_the_path_taken_after_the_junction() -> None:
    """On the shared approach all three routes are candidates; after the turn only the routes
    that share the west exit lane remain, and the other two turns from the south are gone."""
    routes = {r.id: r for r in CROSS.paths}
    pred = Predictor(CROSS, PredictionConfig(d_path=1.0))
    p, _ = _run(pred, routes["S_left"], 9.0, 40)  # 17.5 m along: on the approach
    assert {CROSS.ids[i] for i in p.path} == {"S_left", "S_straight", "S_right"}
    pred = Predictor(CROSS, PredictionConfig(d_path=1.0))
    p, _ = _run(pred, routes["S_left"], 9.0, 40, s0=60.0)  # past the junction
    assert {CROSS.ids[i] for i in p.path} == {"S_left", "E_straight", "N_right"}


def test_empty_intersection_falls_back_to_the_newest_associations() -> None:
    """A vehicle that just entered a path absent from its older history still gets a future."""
    a = straight_path("a", [0, 0], [20, 0])
    b = straight_path("b", [30, 0], [60, 0])
    pred = Predictor(PathMap([a, b]), PredictionConfig(d_path=1.0, history_l=4, history_k=2))
    for k in range(8):
        xy = [[16.0 + k * 2.0, 0.0]]  # leaves a at 20 m, enters b at 30 m
        p = pred.predict(k / FPS, [1], xy, velocity=[[40.0, 0.0]])
    assert [pred.path_map.ids[i] for i in p.path] == ["b"]
    assert p.speed[0] > 10.0


def test_a_path_driven_backwards_is_dropped() -> None:
    """Documented difference: the opposite lane of a two-way road is not a hypothesis.

    The reference predicts the vehicle reversing along it.
    """
    fwd = straight_path("fwd", [0, 0], [100, 0])
    back = straight_path("back", [100, 1.5], [0, 1.5])
    pmap = PathMap([fwd, back])
    pred = Predictor(pmap, PredictionConfig(d_path=2.0))
    history = []
    trees = build_reference_trees({"fwd": fwd.points, "back": back.points})
    for k in range(12):
        xy = fwd.at(20 + 10.0 * k / FPS)
        p = pred.predict(k / FPS, [1], xy[None, :])
        history.append(dict(associate_reference(trees, xy, 2.0)))
    assert [pmap.ids[i] for i in p.path] == ["fwd"]
    ref = predict_reference(history, {"fwd": fwd.points, "back": back.points}, 5, 2, 30)
    assert set(ref) == {"fwd", "back"}
    assert ref["back"][-1][0] > xy[0]  # the reference extrapolates along "back", i.e. it reverses


@pytest.mark.parametrize("reverse_m", [2.0, None])
def test_a_vehicle_that_stops_keeps_the_way_it_came(reverse_m: float | None) -> None:
    """A bus drives south and stands at a stop line, its point jittering between the two lanes
    of a two-way road: standing, its speed along the northbound lane is no longer below
    ``-reverse_tol``, but it came down that lane the wrong way 20 m, so the northbound
    hypothesis stays dropped (``reverse_m``); without the memory it comes back on some ticks."""
    north = straight_path("north", [1.6, -60], [1.6, 60])
    south = straight_path("south", [-1.6, 60], [-1.6, -60])
    pmap = PathMap([north, south])
    pred = Predictor(pmap, PredictionConfig(d_path=2.5, reverse_m=reverse_m))
    rng = np.random.default_rng(3)
    t, y = 0.0, 25.0
    for _ in range(50):  # 2.5 s at 8 m/s, between the lanes (0.2 m nearer the southbound)
        p = pred.predict(t, [1], [[-0.2, y]])
        t, y = t + 1 / FPS, y - 8.0 / FPS
    assert [pmap.ids[i] for i in p.path] == ["south"]
    on_north = 0
    for _ in range(60):  # 3 s standing, the point jittering by 0.3 m
        p = pred.predict(t, [1], [[-0.2, y] + rng.normal(0, 0.3, 2)])
        on_north += "north" in [pmap.ids[i] for i in p.path]
        t += 1 / FPS
    assert (on_north == 0) == (reverse_m is not None), on_north


def test_default_matches_the_reference_where_the_papers_assumptions_hold() -> None:
    """Constant frame rate, constant speed, evenly spaced path, T/N equal to K frames.

    Then one index step per history step is exactly speed * K / fps, and both place the n-th
    future point at the same place (up to the reference's rounding to a path point).
    """
    route = straight_path("r", [0, 0], [300, 0])
    l_, k_, n = 5, 2, 30
    cfg = PredictionConfig(
        d_path=1.0, history_l=l_, history_k=k_, n_future=n, horizon_s=n * k_ / FPS
    )
    pred = Predictor(PathMap([route]), cfg)
    trees = build_reference_trees({"r": route.points})
    history = []
    speed = 10.0
    for k in range(20):
        xy = route.at(5.0 + speed * k / FPS)
        p = pred.predict(k / FPS, [1], xy[None, :])
        history.append(dict(associate_reference(trees, xy, 1.0)))
    ref = predict_reference(history, {"r": route.points}, l_, k_, n)
    assert list(ref) == ["r"]
    np.testing.assert_allclose(p.future[0], ref["r"], atol=0.25)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"d_path": 0}, "d_path"),
        ({"n_future": 1}, "n_future"),
        ({"horizon_s": 0}, "horizon_s"),
        ({"history_l": 0}, "history_l"),
        ({"cue_s": 0.0}, "cue_s"),
        ({"cue_se": -1.0}, "cue_se"),
        ({"reverse_m": -1.0}, "reverse_m"),
        ({"heading_m": 0.0}, "heading_m"),
        ({"heading_m": 50.0}, "heading_m"),
        ({"heading_sigma": 0.0}, "heading_sigma"),
        ({"heading_tol": -0.1}, "heading_tol"),
    ],
)
def test_bad_prediction_config_names_the_argument(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        PredictionConfig(**kwargs)


def test_tracks_that_leave_are_forgotten_and_new_ones_start_clean() -> None:
    route = straight_path("r", [0, 0], [100, 0])
    pred = Predictor(PathMap([route]), PredictionConfig(min_age=1))
    pred.predict(0.0, [1, 2], [[10, 0], [50, 0]])
    p = pred.predict(0.05, [2, 3], [[50.5, 0], [70, 0]])
    assert sorted(p.owner.tolist()) == [2, 3]
    assert pred.history.ids.tolist() == [2, 3]


def test_young_tracks_are_not_predicted_until_their_window_is_full() -> None:
    """Regression: a track 3 frames old got a slope from 2-3 noisy points and 'collided' with a
    vehicle 20 m ahead driving the same way."""
    route = straight_path("r", [0, 0], [200, 0])
    cfg = PredictionConfig(history_l=5, history_k=2)  # window of 9 ticks
    pred = Predictor(PathMap([route]), cfg)
    counts = [len(pred.predict(k / FPS, [1], [[10 + k * 0.5, 0]])) for k in range(12)]
    assert counts[: cfg.span - 1] == [0] * (cfg.span - 1)
    assert all(c == 1 for c in counts[cfg.span - 1 :])


def test_a_coasting_track_is_not_predicted_by_the_pipeline() -> None:
    """Regression: a stale track coasting on a wrong, low velocity "collided" with the track
    that took over its detections."""
    from vtwin.common.pipeline import SitePipeline
    from vtwin.common.tracking import TrackerConfig

    route = straight_path("r", [0, 0], [200, 0])
    pipe = SitePipeline(
        PathMap([route]),
        TrackerConfig(min_hits=1, max_missed_s=1.0),
        PredictionConfig(min_age=1, max_coast_s=0.1),
    )
    for k in range(10):
        tick = pipe.step(k / FPS, [[10 + k * 0.5, 0]])
    assert tick.predictions.owner.tolist() == [1]
    for k in range(10, 14):  # detections stop: the track coasts
        tick = pipe.step(k / FPS, np.zeros((0, 2)))
    assert len(tick.tracks) == 1 and len(tick.predictions) == 0


@pytest.mark.parametrize("fps", [20.0, 10.0])
def test_an_epoch_clock_predicts_the_same_ticks_as_one_from_zero(fps: float) -> None:
    """Live capture times are seconds since 1970 (vtwin up stamps ``start + k / fps``), where
    a time difference carries float rounding of ~2e-7 s; vtwin eval's times start at 0. A
    vehicle missed for exactly ``max_coast_s`` or ``max_missed_s`` worth of frames must coast,
    or be dropped, on the same ticks on both (it did not: on an epoch clock, three frames
    missed at 20 fps were "more than 0.15 s" in 120 of 200 cases)."""
    from vtwin.common.pipeline import SitePipeline
    from vtwin.common.tracking import TrackerConfig

    route = straight_path("r", [0, 0], [800, 0])
    # Gaps of exactly max_coast_s (3 frames) and max_missed_s (10 frames) at many times.
    seen = np.ones(600, dtype=bool)
    for k0 in range(10, 300, 9):
        seen[k0 : k0 + 3] = False
    for k0 in range(300, 590, 16):
        seen[k0 : k0 + 10] = False

    def run(start: float) -> list[tuple[int, ...]]:
        pipe = SitePipeline(
            PathMap([route]),
            TrackerConfig(min_hits=1, max_missed_s=10 / fps),
            PredictionConfig(min_age=1, max_coast_s=3 / fps, history_l=5, history_k=1),
        )
        out = []
        for k in range(len(seen)):
            xy = [[5 + k * 10 / fps, 0]] if seen[k] else np.zeros((0, 2))
            tick = pipe.step(start + k / fps, xy)
            out.append((*tick.tracks.ids.tolist(), -1, *tick.predictions.owner.tolist()))
        return out

    from_zero = run(0.0)
    assert any(len(o) == 1 for o in from_zero)  # ticks with a coasting track not predicted
    for start in (1_766_570_000.0, 1_766_570_000.123, 1.7669e9):
        assert run(start) == from_zero


def test_a_track_seen_every_other_frame_keeps_its_history_through_the_gaps() -> None:
    """A vehicle detected every other frame (half-hidden, or a camera at half the rate) coasts
    between detections: it keeps its history, so it is predicted once its window is full, and
    its speed comes from the frames it was seen on. Dropped from the history at each gap, it
    would never be predicted (measured: a crossing vehicle at 10 fps, never warned)."""
    from vtwin.common.pipeline import SitePipeline
    from vtwin.common.tracking import TrackerConfig

    route = straight_path("r", [0, 0], [200, 0])
    cfg = PredictionConfig(history_l=5, history_k=1, max_coast_s=0.05)
    pipe = SitePipeline(PathMap([route]), TrackerConfig(min_hits=1), cfg)
    predicted = []
    for k in range(30):
        seen = k % 2 == 0
        tick = pipe.step(k / 10.0, [[10 + k * 1.2, 0]] if seen else np.zeros((0, 2)))
        predicted.append(len(tick.predictions))
        if not seen:
            assert len(tick.predictions) == 0  # coasting: not predicted
    assert all(predicted[k] == 1 for k in range(cfg.span + 1, 30, 2))
    last = pipe.step(3.0, [[10 + 30 * 1.2, 0]])
    assert last.predictions.owner.tolist() == [1]
    assert last.predictions.speed[0] == pytest.approx(12.0, abs=0.5)


def _run_braking(
    pred: Predictor, route: RoutePath, v0: float, a: float, n_ticks: int, s0: float = 5.0
):
    """A vehicle slowing at ``a`` m/s^2 from ``v0`` at arc length ``s0`` (stopping where its
    speed reaches 0)."""
    out = None
    for k in range(n_ticks):
        t = k / FPS
        tb = min(t, v0 / -a) if a < 0 else t
        s = s0 + v0 * tb + 0.5 * a * tb**2
        out = pred.predict(t, [3], route.at(s)[None, :])
    return out, (n_ticks - 1) / FPS


def test_a_braking_vehicle_is_forecast_to_stop_where_it_will() -> None:
    """12 m/s braking at 3 m/s^2, seen for 1 s: it stops 1.5 s later, 24 m - 15.75 m ahead.
    At constant speed the forecast runs 15 m past the stop line; with the fitted
    acceleration it stops there."""
    route = straight_path("r", [0, 0], [300, 0])
    v0, a, n = 12.0, -3.0, 21
    truth_stop = route.at(5.0 + v0**2 / (2 * -a))
    ahead = {}
    for ticks in (0, 20):
        cfg = PredictionConfig(horizon_s=3.0, n_future=30, accel_ticks=ticks)
        p, _ = _run_braking(Predictor(PathMap([route]), cfg), route, v0, a, n)
        ahead[ticks] = float(np.hypot(*(p.future[0, -1] - truth_stop)))
    assert ahead[20] < 0.5
    assert ahead[0] > 10.0


def test_acceleration_fit_leaves_a_noisy_constant_speed_alone() -> None:
    """11 m/s, 5 cm position noise: the fitted acceleration moves the 3 s forecast by well
    under a metre."""
    route = straight_path("r", [0, 0], [300, 0])
    cfg = PredictionConfig(horizon_s=3.0, n_future=30, accel_ticks=20)
    errs = []
    for seed in range(5):
        p, t_now = _run(Predictor(PathMap([route]), cfg), route, 11.0, 30, noise=0.05, seed=seed)
        truth = route.at(11.0 * (t_now + p.times))
        errs.append(np.max(np.hypot(*(p.future[0] - truth).T)))
    assert max(errs) < 1.5


@settings(max_examples=200, deadline=None)
@given(
    v=st.floats(0.0, 30.0),
    a=st.floats(-9.0, 3.0),
    accel_s=st.floats(0.1, 3.0),
)
def test_travel_never_goes_back_and_stops_or_cruises(v: float, a: float, accel_s: float) -> None:
    times = np.linspace(0.05, 4.0, 80)
    d = travel(np.array([v]), np.array([a]), times, accel_s)[0]
    assert np.all(np.diff(d) >= -1e-9) and d[0] >= -1e-12
    if a < 0:
        assert d[-1] <= v**2 / (2 * -a) + 1e-6  # never past the stopping point
    else:
        vmax = v + a * accel_s
        assert d[-1] <= vmax * times[-1] + 1e-6
        assert d[-1] >= v * times[-1] - 1e-6


@pytest.mark.parametrize("ticks", [-1, 2])
def test_accel_ticks_shorter_than_the_window_is_refused(ticks: int) -> None:
    with pytest.raises(ValueError, match="accel_ticks"):
        PredictionConfig(accel_ticks=ticks)


def test_a_fast_car_close_to_a_turn_is_not_weighted_as_turning() -> None:
    """The speed-profile cue: at 14 m/s on the shared approach, 12 m before the junction and
    not braking, the car cannot take the right turn (curve speed about 6 m/s at 4.5 m/s^2
    lateral): that hypothesis loses most of its weight; at 5 m/s every route stays
    plausible."""
    routes = {r.id: r for r in CROSS.paths}
    cfg = PredictionConfig(d_path=1.0)
    w = {}
    for speed in (14.0, 5.0):
        pred = Predictor(CROSS, cfg)
        start = 38.0 - speed * 39 / FPS  # every run ends 12 m before the junction (s = 50)
        p, _ = _run(pred, routes["S_straight"], speed, 40, s0=start)
        w[speed] = {CROSS.ids[i]: float(x) for i, x in zip(p.path, p.weight, strict=True)}
    assert w[14.0]["S_right"] < 0.25 * w[14.0]["S_straight"]
    assert w[5.0]["S_right"] == pytest.approx(w[5.0]["S_straight"], rel=0.2)
    # Without the cue (the previous release), all three alike.
    pred = Predictor(CROSS, PredictionConfig(d_path=1.0, turn_lateral=None, weight_floor=0.0))
    p, _ = _run(pred, routes["S_straight"], 14.0, 40, s0=38.0 - 14.0 * 39 / FPS)
    assert np.ptp(p.weight) < 0.05


def test_braking_before_a_junction_that_only_a_turn_explains_weights_the_turn() -> None:
    """The speed-profile cue the other way round: slowing at 3.5 m/s^2 from 12 m/s to about
    7 m/s, 15 m before the junction, is what a right turn (curve speed about 6 m/s) asks and
    what going straight does not: the right turn takes more weight than the straight route.
    Without the cue, and for a car that does not brake, the two weigh alike."""
    routes = {r.id: r for r in CROSS.paths}
    w = {}
    for name, cfg, a in (
        ("cue", PredictionConfig(d_path=1.0), -3.5),
        ("off", PredictionConfig(d_path=1.0, brake_slack=None), -3.5),
        ("steady", PredictionConfig(d_path=1.0), 0.0),
    ):
        v0, t_end = (12.0 if a else 7.0), 29 / FPS
        s0 = 35.0 - (v0 * t_end + 0.5 * a * t_end**2)  # every run ends at s = 35
        p, _ = _run_braking(Predictor(CROSS, cfg), routes["S_straight"], v0, a, 30, s0)
        w[name] = {CROSS.ids[i]: float(x) for i, x in zip(p.path, p.weight, strict=True)}
    assert w["cue"]["S_right"] > 1.5 * w["cue"]["S_straight"], w["cue"]
    for name in ("off", "steady"):
        assert w[name]["S_right"] == pytest.approx(w[name]["S_straight"], rel=0.05), w[name]


def _turn_shares(cfg: PredictionConfig, seed: int) -> np.ndarray:
    """The right turn's share, tick by tick over its last 1.2 s, of a car holding 11 m/s on
    the shared approach of the crossroads, its position noisy along the lane as a tracked
    video box is (0.3 m; each tick's error 0.8 of the last one's plus a fresh part): the
    noise makes its fitted acceleration swing."""
    route = {r.id: r for r in CROSS.paths}["S_straight"]
    rng = np.random.default_rng(seed)
    pred, err, shares = Predictor(CROSS, cfg), 0.0, []
    for k in range(50):
        err = 0.8 * err + 0.6 * 0.3 * rng.normal()
        p = pred.predict(k / FPS, [1], route.at(5.0 + 11.0 * k / FPS + err)[None, :])
        if k >= 25 and len(p):
            shares.append(_share(p, CROSS, "S_right"))
    return np.array(shares)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize(
    "option", [{"cue_s": 0.25}, {"cue_se": 2.0}], ids=["smoothed", "standard error"]
)
def test_a_noisy_braking_estimate_does_not_swing_the_route_weights(option: dict, seed: int) -> None:
    """With the speed-profile cue taken from each tick's braking estimate as it is, one noisy
    estimate moves the right turn's share by 0.48-0.50 in a tick; smoothed over ``cue_s``, or
    discounted by the estimate's standard error (``cue_se``), by at most a third of that."""
    plain = {"d_path": 1.0, "cue_s": None, "cue_se": None}
    alone = np.abs(np.diff(_turn_shares(PredictionConfig(**plain), seed)))
    eased = np.abs(np.diff(_turn_shares(PredictionConfig(**{**plain, **option}), seed)))
    assert alone.max() > 0.3
    assert eased.max() < alone.max() / 3


def test_clear_braking_still_weights_the_turn_with_both_eased_cues() -> None:
    """The braking of the test above (3.5 m/s^2 before the junction, noise-free): with the cue
    smoothed and discounted by its standard error, the right turn still takes the weight."""
    routes = {r.id: r for r in CROSS.paths}
    v0, a, t_end = 12.0, -3.5, 29 / FPS
    s0 = 35.0 - (v0 * t_end + 0.5 * a * t_end**2)
    cfg = PredictionConfig(d_path=1.0, cue_s=0.25, cue_se=2.0)
    p, _ = _run_braking(Predictor(CROSS, cfg), routes["S_straight"], v0, a, 30, s0)
    assert _share(p, CROSS, "S_right") > 1.5 * _share(p, CROSS, "S_straight")


def test_the_smoothed_cue_starts_at_a_new_hypothesis_own_and_moves_part_way() -> None:
    hist = AssociationHistory(len(CROSS), 4)
    assoc = CROSS.associate(np.zeros((1, 2)), 1.0)
    rows, paths = np.array([0, 0]), np.array([0, 1])
    hist.record(0.0, [5], assoc)
    np.testing.assert_allclose(hist.smooth_cue(rows, paths, np.array([-2.0, 0.0]), 0.25), [-2, 0])
    np.testing.assert_allclose(
        hist.smooth_cue(rows, paths, np.array([0.0, -4.0]), 0.25), [-1.5, -1]
    )
    hist.record(0.05, [6], assoc)  # another track: nothing carried over
    np.testing.assert_allclose(hist.smooth_cue(rows, paths, np.array([-3.0, 0.0]), 0.25), [-3, 0])


def _share(p, path_map: PathMap, path: str) -> float:
    """The weight of ``path`` among the track's hypotheses (0 if it is not one)."""
    i = path_map.ids.index(path)
    return float(p.weight[p.path == i].sum())


def _fork(spread: float = 30.0) -> PathMap:
    """Two routes sharing 50 m of approach, then parting: one straight, one bearing off."""
    base = [[0.0, 0.0], [50.0, 0.0]]
    on = resample_polyline(np.array([*base, [100.0, 0.0]]), 0.25)
    off = resample_polyline(np.array([*base, [100.0, spread]]), 0.25)
    return PathMap([RoutePath("on", on), RoutePath("off", off)])


def test_the_route_posterior_keeps_a_lane_followed_for_seconds_through_noisy_ticks() -> None:
    """Two parallel lanes 1.6 m apart, a car on one with 0.6 m of position noise: summed over
    the track's life the posterior stays on its lane; the mean over the last few ticks (the
    previous release) swings with each noisy tick."""
    a, b = straight_path("a", [0, 0], [300, 0]), straight_path("b", [0, 1.6], [300, 1.6])
    pm = PathMap([a, b])
    mins = {}
    for name, cfg in {
        "life": PredictionConfig(evidence_s=0.5, evidence_tol=0.0),
        "window": PredictionConfig(),
    }.items():
        pred, rng, shares = Predictor(pm, cfg), np.random.default_rng(3), []
        for k in range(120):
            xy = a.at(10.0 * k / FPS)[None, :] + rng.normal(0, 0.6, (1, 2))
            p = pred.predict(k / FPS, [1], xy)
            if k >= 60 and len(p):
                shares.append(_share(p, pm, "a"))
        mins[name] = min(shares)
    assert mins["life"] > 0.95
    assert mins["window"] < mins["life"] - 0.2


def test_where_two_routes_part_the_one_driven_takes_the_weight_within_a_second() -> None:
    pm = _fork()
    off = pm.paths[pm.ids.index("off")]
    pred = Predictor(pm, PredictionConfig(turn_lateral=None))  # the lateral evidence alone
    shares = {}
    for k in range(100):
        t = k / FPS
        p = pred.predict(t, [1], off.at(15.0 * t)[None, :])
        shares[k] = _share(p, pm, "off") if len(p) else float("nan")
    assert shares[60] == pytest.approx(0.5, abs=0.02)  # 45 m: on the shared approach
    # The routes are 1.5 m apart 52.5 m along, 0.17 s after the fork at 15 m/s.
    assert shares[90] > 0.95  # 67.5 m: 0.8 s after the fork


@pytest.mark.parametrize("spread", [10.0, 20.0])
def test_the_way_a_car_turns_tells_the_routes_apart_before_its_offset_does(spread: float) -> None:
    """Where a route bears off gently (10 or 20 m over 50), a car on it a few metres past the
    split is still close to the straight route, but its way already follows the route it
    drives: the heading cue gives that route the weight sooner than the lateral offsets alone,
    and on the shared approach it changes nothing."""
    pm = _fork(spread)
    off = pm.paths[pm.ids.index("off")]
    shares: dict[str, dict[int, float]] = {}
    for name, heading_m in {"heading": 5.0, "offsets alone": None}.items():
        pred = Predictor(pm, PredictionConfig(turn_lateral=None, heading_m=heading_m))
        shares[name] = {}
        for k in range(80):
            t = k / FPS
            p = pred.predict(t, [1], off.at(15.0 * t)[None, :])
            shares[name][k] = _share(p, pm, "off") if len(p) else float("nan")
    assert shares["heading"][60] == pytest.approx(0.5, abs=0.02)  # 45 m: the shared approach
    assert shares["heading"][60] == pytest.approx(shares["offsets alone"][60], abs=1e-9)
    # 55.5 m along: 5.5 m past the split, 1.1 m (10 m spread) or 2.2 m off the straight route.
    k = 74
    assert shares["heading"][k] > shares["offsets alone"][k] + 0.1
    assert shares["heading"][k] > 0.65


def test_a_track_driving_its_paths_way_gets_no_heading_penalty() -> None:
    """On a straight path, a track driving along it and one driving across it: the first's
    cue is 0 (log factor), the second's the set penalty for its 90 degrees."""
    pm = PathMap([straight_path("a", [0, 0], [200, 0])])
    cfg = PredictionConfig(heading_m=5.0, heading_sigma=0.2, heading_tol=0.05)
    pred = Predictor(pm, cfg)
    for k in range(40):  # trails of 19.5 m along the path and 7.8 m across it
        pred.predict(k / FPS, [1, 2], [[10.0 + 0.5 * k, 0.0], [60.0, -4.0 + 0.2 * k]])
    rows = np.array([0, 1])
    paths = np.zeros(2, dtype=np.int64)
    s_now = np.array([10.0 + 0.5 * 39, 60.0])
    pos = np.array([[10.0 + 0.5 * 39, 0.0], [60.0, -4.0 + 0.2 * 39]])
    cue = pred._heading_cue(rows, paths, s_now, pos)
    assert cue[0] == pytest.approx(0.0, abs=1e-9)
    assert cue[1] == pytest.approx(-0.5 * ((np.pi / 2 - 0.05) / 0.2) ** 2, rel=1e-6)


def test_turn_counts_weigh_routes_before_they_part_and_a_rare_one_keeps_its_floor() -> None:
    from vtwin.common.rules import SiteRules

    for counts, want in (({"on": 9.0, "off": 1.0}, 0.1), ({"on": 1000.0, "off": 0.0}, 0.05 / 1.05)):
        pm0 = _fork()
        pm = PathMap(pm0.paths, rules=SiteRules(turn_counts=counts))
        on = pm.paths[pm.ids.index("on")]
        pred = Predictor(pm, PredictionConfig())
        for k in range(40):
            p = pred.predict(k / FPS, [1], on.at(10.0 * k / FPS)[None, :])
        assert _share(p, pm, "off") == pytest.approx(want, rel=0.02), counts
        plain = Predictor(pm, PredictionConfig(turn_prior=False))
        for k in range(40):
            p = plain.predict(k / FPS, [1], on.at(10.0 * k / FPS)[None, :])
        assert _share(p, pm, "off") == pytest.approx(0.5, abs=0.01)


def test_a_track_that_finishes_on_a_route_counts_for_it_and_an_undecided_one_for_none() -> None:
    pm = _fork()
    off = pm.paths[pm.ids.index("off")]
    pred = Predictor(pm, PredictionConfig(turn_lateral=None))
    for k in range(100):  # 74 m along "off": decided
        pred.predict(k / FPS, [1], off.at(15.0 * k / FPS)[None, :])
    for k in range(100, 130):  # track 1 gone; track 2 on the shared approach: undecided
        p = pred.predict(k / FPS, [2], off.at(15.0 * (k - 100) / FPS)[None, :])
    assert pred.turn_counts.tolist() == [0.0, 1.0]  # pm.ids: on, off
    # What track 1 did is now the prior of track 2, which has shown nothing yet.
    assert _share(p, pm, "off") == pytest.approx(1 / 1.05, rel=1e-3)
    pred.predict(130 / FPS, [], np.zeros((0, 2)))
    assert dict(zip(pm.ids, pred.turn_counts.tolist(), strict=True)) == {"on": 0.0, "off": 1.0}
    assert pred.seen_counts() == {"off": 1.0}


def test_counts_seen_by_a_previous_run_join_the_prior_and_unknown_paths_are_named() -> None:
    """What a restarted tracker reads back: the previous run's seen counts add to path
    building's, weigh the routes as if seen now, and are kept apart from path building's."""
    from vtwin.common.rules import SiteRules

    pm = PathMap(_fork().paths, rules=SiteRules(turn_counts={"on": 1.0, "off": 1.0}))
    on = pm.paths[pm.ids.index("on")]
    pred = Predictor(pm, PredictionConfig())
    assert pred.add_seen({"on": 8.0, "gone": 3.0}) == ["gone"]
    assert pred.seen_counts() == {"on": 8.0}
    assert dict(zip(pm.ids, pred.turn_counts.tolist(), strict=True)) == {"on": 9.0, "off": 1.0}
    for k in range(40):  # on the shared approach
        p = pred.predict(k / FPS, [1], on.at(10.0 * k / FPS)[None, :])
    assert _share(p, pm, "off") == pytest.approx(0.1, rel=0.02)


def test_a_path_that_ends_hands_the_vehicle_to_the_path_that_goes_on() -> None:
    """Zone B's exit lane ends where zone C's approach began 20 m before: a car on the overlap
    is forecast along C's path only (B's would go straight past its end); the previous
    release keeps both."""
    b_exit = straight_path("B:exit", [0, 0], [60, 0])
    c_on = straight_path("C:on", [40, 0], [200, 0])
    pm = PathMap([b_exit, c_on])
    for cfg, at_45 in (
        (PredictionConfig(), {"C:on"}),
        (PredictionConfig(continue_paths=False), {"B:exit", "C:on"}),
    ):
        pred = Predictor(pm, cfg)
        kept = {}
        for k in range(80):  # 8 m/s from x = 20 m
            t = k / FPS
            p = pred.predict(t, [1], np.array([[20.0 + 8.0 * t, 0.0]]))
            kept[round(20.0 + 8.0 * t, 1)] = {pm.ids[i] for i in p.path}
        assert kept[45.2] == at_45
        assert kept[51.6] == at_45
        # Before the overlap only B's path is there: nothing to hand over to.
        assert kept[30.0] == {"B:exit"}


def test_a_short_turn_is_not_handed_to_the_longer_straight_route_beside_it() -> None:
    """The right turn of a junction ends 25 m after the split, the straight route goes on:
    a fast car on the shared approach keeps both (the straight one does not pass by the
    turn's end, so it does not continue it)."""
    straight = straight_path("straight", [0, 0], [200, 0])
    turn = RoutePath(
        "turn", resample_polyline(np.array([[0.0, 0.0], [50.0, 0.0], [60.0, -20.0]]), 0.25)
    )
    pm = PathMap([straight, turn])
    pred = Predictor(pm, PredictionConfig(turn_lateral=None))
    for k in range(60):  # 15 m/s: at 44 m, 28 m before the turn's end, reach 45 m
        p = pred.predict(k / FPS, [1], np.array([[15.0 * k / FPS, 0.0]]))
    assert {pm.ids[i] for i in p.path} == {"straight", "turn"}


def _joining() -> PathMap:
    """Two routes onto one road: ``through`` comes from the west along it, ``entry`` comes
    down from the north and joins it at x = 60 m (a roundabout's entry onto its ring, a
    side road onto a main one)."""
    through = straight_path("through", [0, 0], [160, 0])
    entry = RoutePath(
        "entry",
        resample_polyline(np.array([[60.0, 60.0], [60.0, 8.0], [68.0, 0.0], [160.0, 0.0]]), 0.25),
    )
    return PathMap([through, entry])


def _kept(
    pm: PathMap, cfg: PredictionConfig, start: float, xs: list[float]
) -> dict[float, set[str]]:
    """The hypotheses of a car driving east along y = 0 from ``start`` at 10 m/s, at ``xs``."""
    pred, out = Predictor(pm, cfg), {}
    for k in range(int((max(xs) - start) / 10.0 * FPS) + 1):
        x = start + 10.0 * k / FPS
        p = pred.predict(k / FPS, [1], np.array([[x, 0.0]]))
        if any(abs(x - q) < 0.26 for q in xs):
            out[min(xs, key=lambda q: abs(x - q))] = {pm.ids[i] for i in p.path}
    return out


def test_a_car_that_came_along_the_road_is_not_given_the_route_that_joined_it() -> None:
    """The car on the through road passes the entry's junction: the entry's route, which it
    never drove, is not one of its hypotheses (on the ring, a circulating car was given each
    entry's turns); the previous release (arrival_m None) keeps it."""
    pm = _joining()
    now = _kept(pm, PredictionConfig(turn_lateral=None), 0.0, [40.0, 100.0, 140.0])
    assert now[40.0] == {"through"}
    assert now[100.0] == now[140.0] == {"through"}
    before = _kept(pm, PredictionConfig(turn_lateral=None, arrival_m=None), 0.0, [100.0, 140.0])
    assert before[100.0] == before[140.0] == {"through", "entry"}


def test_a_car_first_seen_on_the_shared_road_keeps_both_routes() -> None:
    """Seen only after the junction, a car may have come either way: both stay."""
    pm = _joining()
    kept = _kept(pm, PredictionConfig(turn_lateral=None), 75.0, [100.0, 140.0])
    assert kept[100.0] == kept[140.0] == {"through", "entry"}


def test_a_lane_change_keeps_the_new_lanes_route() -> None:
    """A car moving over to the next lane (3.2 m) takes that lane's route with it."""
    a, b = straight_path("a", [0, 0], [200, 0]), straight_path("b", [0, 3.2], [200, 3.2])
    pm = PathMap([a, b])
    pred, seen = Predictor(pm, PredictionConfig(turn_lateral=None)), {}
    for k in range(220):  # 10 m/s; over to lane b between x = 50 and 70 m
        x = 10.0 * k / FPS
        y = float(np.clip((x - 50.0) / 20.0, 0.0, 1.0)) * 3.2
        p = pred.predict(k / FPS, [1], np.array([[x, y]]))
        seen[round(x)] = {pm.ids[i] for i in p.path}
    assert seen[40] == {"a"}
    assert "b" in seen[75] and seen[100] == {"b"}


def test_a_tracks_trail_says_where_it_was_so_many_metres_back() -> None:
    """Driven east at 10 m/s: 25 m of travel ago it was 25 m west (to the trail's 0.5 m
    spacing); a track that has not gone that far, or is new, has no answer (NaN)."""
    route = straight_path("r", [0, 0], [200, 0])
    pred = Predictor(PathMap([route]), PredictionConfig())
    for k in range(60):  # to x = 29.5 m
        pred.predict(k / FPS, [1, 2], np.array([[0.5 * k, 0.0], [100.0 + 0.1 * k, 0.0]]))
    hist = pred.history
    back = hist.position_back(np.array([0, 1]), 25.0)
    assert back[0] == pytest.approx([29.5 - 25.0, 0.0], abs=0.6)
    assert np.isnan(back[1]).all()  # track 2 went 5.9 m
