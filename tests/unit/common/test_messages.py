from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtwin.common.messages import (
    MAX_BOXES,
    CollisionMessage,
    DetectionsMessage,
    HypothesisMessage,
    MessageError,
    TrackMessage,
    TracksMessage,
    decode_collision,
    decode_detections,
    decode_tracks,
    encode,
)

DET = DetectionsMessage(
    cam="cam1",
    seq=3,
    t=1700000000.25,
    size=(1280, 720),
    boxes=np.array([[10, 20, 50, 60, 0.9, 0], [100, 100, 140, 180, 0.6, 2]]),
)
TRK = TracksMessage(
    seq=9,
    t=1700000000.3,
    horizon_s=3.0,
    tracks=(
        TrackMessage(
            id=4,
            xy=(1.5, -2.0),
            speed=9.5,
            heading=1.57,
            cams=("cam1", "cam2"),
            hyps=(HypothesisMessage("S_left", 120, np.array([[1.5, 0.0], [1.0, 2.0]])),),
        ),
    ),
)
COL = CollisionMessage(
    t=1700000000.3,
    ids=(2, 4),
    p=0.5,
    n_comb=2,
    n_col=1,
    paths=("N_left", "S_straight"),
    at=(0.2, -0.3),
    in_s=1.4,
    zone="z1",
)


def test_detections_round_trip() -> None:
    back = decode_detections(encode(DET))
    assert (back.cam, back.seq, back.t, back.size) == (DET.cam, DET.seq, DET.t, DET.size)
    np.testing.assert_array_equal(back.boxes, DET.boxes)


def test_tracks_round_trip() -> None:
    back = decode_tracks(encode(TRK))
    assert back.tracks[0].cams == ("cam1", "cam2")
    assert back.tracks[0].hyps[0].path == "S_left"
    np.testing.assert_array_equal(back.tracks[0].hyps[0].future, TRK.tracks[0].hyps[0].future)
    assert (back.seq, back.t, back.horizon_s) == (TRK.seq, TRK.t, TRK.horizon_s)


def test_collision_round_trip() -> None:
    assert decode_collision(encode(COL)) == COL


def _with(msg: Any, **changes: Any) -> bytes:
    d = msg.to_wire()
    for k, v in changes.items():
        if v is ...:
            del d[k]
        else:
            d[k] = v
    return bytes(msgpack.packb(d))


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        (b"\xc1garbage", "payload"),
        (msgpack.packb([1, 2]), "payload"),
        (_with(DET, v=2), "v"),
        (_with(DET, v=...), "v"),
        (_with(DET, cam=...), "cam"),
        (_with(DET, cam=""), "cam"),
        (_with(DET, seq=-1), "seq"),
        (_with(DET, seq=1.5), "seq"),
        (_with(DET, t=math.nan), "t"),
        (_with(DET, t=math.inf), "t"),
        (_with(DET, size=[1280]), "size"),
        (_with(DET, size=[0, 720]), "size[0]"),
        (_with(DET, boxes="x"), "boxes"),
        (_with(DET, boxes=[[1, 2, 3]]), "boxes[0]"),
        (_with(DET, boxes=[[1, 2, 3, 4, 0.5, "car"]]), "boxes[0][5]"),
        (_with(DET, boxes=[[1, 2, 3, math.nan, 0.5, 0]]), "boxes[0][3]"),
        (_with(DET, boxes=[[5, 2, 3, 4, 0.5, 0]]), "boxes"),
        (_with(DET, boxes=[[0, 0, 1, 1, 1, 0]] * (MAX_BOXES + 1)), "boxes"),
    ],
)
def test_malformed_detections_name_the_field(payload: bytes, field: str) -> None:
    with pytest.raises(MessageError) as err:
        decode_detections(payload)
    assert err.value.field == field


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        (_with(COL, p=1.5), "p"),
        (_with(COL, p=True), "p"),
        (_with(COL, n_col=3), "n_col"),
        (_with(COL, ids=[1]), "ids"),
        (_with(COL, at=[0.0, "x"]), "at[1]"),
        (_with(COL, in_s=-1.0), "in_s"),
        (_with(COL, zone=None), "zone"),
    ],
)
def test_malformed_collisions_name_the_field(payload: bytes, field: str) -> None:
    with pytest.raises(MessageError) as err:
        decode_collision(payload)
    assert err.value.field == field


def test_malformed_track_names_the_nested_field() -> None:
    d = TRK.to_wire()
    d["tracks"][0]["hyps"][0]["future"][1][0] = math.inf
    with pytest.raises(MessageError) as err:
        decode_tracks(msgpack.packb(d))
    assert err.value.field == "tracks[0].hyps[0].future[1][0]"


def test_a_crowded_tracks_message_decodes_to_its_points_and_names_a_bad_one() -> None:
    """Many tracks of several hypotheses (the futures are checked in one pass): every point
    comes back in its own hypothesis, and a bad point deep in the message is still named."""
    rng = np.random.default_rng(0)
    tracks = tuple(
        TrackMessage(
            id=k,
            xy=(float(k), 0.0),
            speed=5.0,
            heading=0.0,
            hyps=tuple(
                HypothesisMessage(f"p{j}", j, rng.normal(size=(30, 2)), w=1 / 3) for j in range(3)
            ),
        )
        for k in range(12)
    )
    msg = TracksMessage(seq=1, t=10.0, horizon_s=3.0, tracks=tracks)
    back = decode_tracks(encode(msg))
    for tr, want in zip(back.tracks, msg.tracks, strict=True):
        assert [h.path for h in tr.hyps] == [h.path for h in want.hyps]
        for h, w in zip(tr.hyps, want.hyps, strict=True):
            np.testing.assert_array_equal(h.future, w.future)
    d = msg.to_wire()
    d["tracks"][7]["hyps"][2]["future"][29][1] = True
    with pytest.raises(MessageError) as err:
        decode_tracks(msgpack.packb(d))
    assert err.value.field == "tracks[7].hyps[2].future[29][1]"
    d["tracks"][7]["hyps"][2]["future"][29] = [1.0, 2.0, 3.0]
    with pytest.raises(MessageError) as err:
        decode_tracks(msgpack.packb(d))
    assert err.value.field == "tracks[7].hyps[2].future[29]"


def test_hypotheses_of_one_tracks_message_share_their_point_count() -> None:
    """Futures are evenly spaced over horizon_s: a hypothesis with another number of points
    (or none) cannot be placed in time, so the message is rejected naming it."""
    d = TRK.to_wire()
    hyp = d["tracks"][0]["hyps"][0]
    d["tracks"][0]["hyps"].append({**hyp, "future": hyp["future"][:1]})
    with pytest.raises(MessageError) as err:
        decode_tracks(msgpack.packb(d))
    assert err.value.field == "tracks[0].hyps[1].future" and "1 points" in str(err.value)
    hyp["future"] = []
    with pytest.raises(MessageError, match="at least 1 point"):
        decode_tracks(msgpack.packb(d))


def test_a_tracks_message_with_futures_over_no_time_is_rejected() -> None:
    """Futures of two or more points spread over horizon_s 0 have no time step (the collision
    stage divided by it); found by the decoder fuzz test."""
    d = TRK.to_wire()
    assert len(d["tracks"][0]["hyps"][0]["future"]) >= 2
    d["horizon_s"] = 0.0
    with pytest.raises(MessageError) as err:
        decode_tracks(msgpack.packb(d))
    assert err.value.field == "horizon_s" and "> 0" in str(err.value)


json_like = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=5)
    | st.binary(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=5)
    ),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=200), json_like.map(lambda x: msgpack.packb(x))))
def test_decoders_reject_garbage_only_with_message_error(payload: bytes) -> None:
    """A subscriber must never crash on a payload: anything invalid is a MessageError."""
    for decode in (decode_detections, decode_tracks, decode_collision):
        try:
            decode(payload)
        except MessageError:
            pass


@settings(max_examples=150, deadline=None)
@given(st.dictionaries(st.sampled_from(list(COL.to_wire())), json_like, max_size=4))
def test_collision_with_fields_replaced_by_garbage(changes: dict) -> None:
    d = {**COL.to_wire(), **changes}
    try:
        msg = decode_collision(msgpack.packb(d))
    except MessageError:
        return
    assert 0.0 <= msg.p <= 1.0 and 0 <= msg.n_col <= msg.n_comb


def test_signal_message_round_trips_and_bad_states_are_named() -> None:
    from vtwin.common.messages import SignalMessage, decode_signal

    m = SignalMessage(t=12.5, tls="A", state="GGgrrrGGg", next_change_s=3.0)
    assert decode_signal(encode(m)) == m
    bare = SignalMessage(t=1.0, tls="A", state="r")
    assert decode_signal(encode(bare)).next_change_s is None
    import msgpack

    bad = msgpack.packb({"v": 1, "t": 1.0, "tls": "A", "state": "GXr"})
    with pytest.raises(MessageError, match="unknown signal letters"):
        decode_signal(bad)
    empty = msgpack.packb({"v": 1, "t": 1.0, "tls": "A", "state": ""})
    with pytest.raises(MessageError, match="state"):
        decode_signal(empty)


def test_collision_message_optional_fields_round_trip_and_old_ones_decode() -> None:
    from vtwin.common.messages import CollisionMessage, decode_collision

    m = CollisionMessage(
        1.0, (1, 2), 0.7, 4, 2, ("a", "b"), (0.0, 1.0), 1.5, "Z", "rear-end", 1, True
    )
    assert decode_collision(encode(m)) == m
    old = CollisionMessage(1.0, (1, 2), 0.7, 4, 2, ("a", "b"), (0.0, 1.0), 1.5, "Z")
    wire = old.to_wire()
    assert "kind" not in wire and "alarm" not in wire
    assert decode_collision(encode(old)) == old


def test_detections_say_when_they_were_sent_and_status_carries_clock_offsets() -> None:
    from dataclasses import replace

    from vtwin.common.messages import StatusMessage, decode_status

    sent = replace(DET, sent=1700000000.31)
    assert decode_detections(encode(sent)).sent == 1700000000.31
    assert "sent" not in DET.to_wire() and decode_detections(encode(DET)).sent is None
    st = StatusMessage(1.0, "tracker", "i", {"cam1": "clock"}, {}, {}, {"cam1": -0.4})
    assert decode_status(encode(st)).offsets == {"cam1": -0.4}
    assert "offsets" not in replace(st, offsets={}).to_wire()
    with pytest.raises(MessageError) as e:
        decode_detections(msgpack.packb({**DET.to_wire(), "sent": "noon"}))
    assert e.value.field == "sent"
    with pytest.raises(MessageError) as e:
        decode_status(msgpack.packb({**st.to_wire(), "offsets": {"cam1": math.inf}}))
    assert "offsets" in e.value.field


def test_detections_name_their_classes_and_a_bad_name_map_is_named() -> None:
    from dataclasses import replace

    named = replace(DET, classes={0: "car", 5: "bus"})
    assert decode_detections(encode(named)).classes == {0: "car", 5: "bus"}
    assert "classes" not in DET.to_wire() and decode_detections(encode(DET)).classes is None
    for bad in (["car"], {"x": "car"}, {"-1": "car"}, {"²": "car"}, {"0": ""}, {"0": 3}):
        with pytest.raises(MessageError) as e:
            decode_detections(msgpack.packb({**DET.to_wire(), "classes": bad}))
        assert "classes" in e.value.field, bad
