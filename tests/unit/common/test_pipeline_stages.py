"""The stages as the services run them: tracks messages carry what the collision test needs."""

from __future__ import annotations

import dataclasses

import numpy as np

from tests.helpers import line, predictions
from vtwin.common.collision import CollisionConfig, assess_collisions
from vtwin.common.messages import decode_tracks, encode
from vtwin.common.pipeline import (
    CollisionStage,
    TickResult,
    predictions_from_tracks,
    tracks_message,
)
from vtwin.common.tracking import TrackSnapshot


def _tick(pred) -> TickResult:  # type: ignore[no-untyped-def]
    ids = np.unique(pred.owner)
    n = len(ids)
    snap = TrackSnapshot(
        ids=ids.astype(np.int64),
        xy=pred.future[[int(np.flatnonzero(pred.owner == i)[0]) for i in ids], 0],
        velocity=np.zeros((n, 2)),
        confirmed=np.ones(n, bool),
        det=np.arange(n, dtype=np.int64),
        last_hit=np.zeros(n),
    )
    return TickResult(t=5.0, tracks=snap, predictions=pred)


def _crossing():  # type: ignore[no-untyped-def]
    t = 3.0 * np.arange(1, 31) / 30
    return predictions(
        {
            1: {"p_east": line([-15, 0], [10, 0], t), "p_north": line([-15, 0], [10, 1], t)},
            2: {"p_south": line([0, 15], [0, -10], t)},
            3: {"p_far": line([100, 100], [0, 10], t)},
        },
        t,
    )


def test_the_collision_test_on_a_decoded_tracks_message_equals_the_in_process_one() -> None:
    pred = _crossing()
    msg = tracks_message(0, _tick(pred), [("cam1",), ("cam2",), ()], horizon_s=3.0)
    got = predictions_from_tracks(decode_tracks(encode(msg)))
    cfg = CollisionConfig()
    assert assess_collisions(got, cfg) == assess_collisions(pred, cfg)
    assert [tr.cams for tr in msg.tracks] == [("cam1",), ("cam2",), ()]


def test_a_risk_is_published_while_it_lasts_and_cleared_once() -> None:
    pred = _crossing()
    stage = CollisionStage(CollisionConfig(), lambda xy: "Z1")
    msg = tracks_message(0, _tick(pred), [(), (), ()], 3.0)
    first, risks = stage.step(msg)
    assert [m.ids for m in first] == [(1, 2)] and first[0].p > 0 and first[0].zone == "Z1"
    again, _ = stage.step(msg)
    assert [m.p for m in again] == [first[0].p]
    # The pair is gone: one message with p = 0, then nothing.
    empty = tracks_message(
        1, _tick(predictions({3: {"p_far": pred.future[-1]}}, pred.times)), [()], 3.0
    )
    cleared, _ = stage.step(empty)
    assert [(m.ids, m.p) for m in cleared] == [((1, 2), 0.0)]
    assert stage.step(empty)[0] == []


def test_the_braking_test_gets_the_speeds_through_the_wire() -> None:
    """Regression: the tracks message carries future points only and the decoded hypotheses
    had speed 0, so the braking test saw no closing speed and passed every follower. A car
    8 m behind another closing at 12 m/s cannot brake in time: a risk on both sides."""
    t = 3.0 * np.arange(1, 31) / 30
    pred = predictions(
        {1: {"lane": line([0, 0], [14, 0], t)}, 2: {"lane": line([8, 0], [2, 0], t)}}, t
    )
    pred = dataclasses.replace(pred, speed=np.array([14.0, 2.0]))
    got = predictions_from_tracks(
        decode_tracks(encode(tracks_message(0, _tick(pred), [(), ()], 3.0)))
    )
    np.testing.assert_allclose(got.speed, [14.0, 2.0], atol=1e-6)
    cfg = CollisionConfig(same_way="brake")
    assert [r.ids for r in assess_collisions(got, cfg)] == [(1, 2)]
    assert assess_collisions(got, cfg) == assess_collisions(pred, cfg)
