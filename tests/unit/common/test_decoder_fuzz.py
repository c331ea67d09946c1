"""Every decoder a subscriber uses, fuzzed: random bytes, random msgpack documents, and valid
messages with fields (nested ones too) replaced by wrong types, NaN, inf, huge numbers, huge
arrays or a wrong ``v``. A decoder either returns a message that keeps its invariants or
raises :class:`MessageError` naming a field: never anything else. The services count each
rejection by that field in status (tests/integration/test_service_errors.py)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtwin.common.collision import CollisionConfig
from vtwin.common.messages import (
    CollisionMessage,
    DetectionsMessage,
    HypothesisMessage,
    MessageError,
    StatusMessage,
    TrackMessage,
    TracksMessage,
    decode_collision,
    decode_detections,
    decode_status,
    decode_tracks,
    encode,
)
from vtwin.common.pipeline import CollisionStage
from vtwin.services.logger import parse_history_parameters, selector_parameters

DET = DetectionsMessage("cam1", 3, 1.7e9, (1280, 720), np.array([[10, 20, 50, 60, 0.9, 2.0]]))
HYP = HypothesisMessage("S_left", 120, np.array([[1.5, 0.0], [1.0, 2.0], [0.5, 4.0]]), 0.5)
TRK = TracksMessage(
    9, 1.7e9, 3.0, (TrackMessage(4, (1.5, -2.0), 9.5, 1.57, ("cam1",), (HYP, HYP)),)
)
COL = CollisionMessage(1.7e9, (2, 4), 0.5, 2, 1, ("N", "S"), (0.2, -0.3), 1.4, "z1")
STATUS = StatusMessage(1.7e9, "tracker", "1-ab", {"cam1": "up"}, {"ticks": 3}, {"a": "b"})

DECODERS: dict[str, tuple[Callable[[bytes], Any], Any]] = {
    "detections": (decode_detections, DET),
    "tracks": (decode_tracks, TRK),
    "collision": (decode_collision, COL),
    "status": (decode_status, STATUS),
}

# Values that break careless code: wrong types, non-finite and huge numbers, huge arrays.
nasty = st.one_of(
    st.none(),
    st.booleans(),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 2**63, -(2**63), 2**64 - 1]),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(),
    st.text(max_size=300),
    st.binary(max_size=8),
    st.just([[0.0] * 6] * 20_000),  # more boxes than allowed
    st.just([0.0] * 100_000),
    st.just({"k" * 10: 1} | {str(i): i for i in range(5000)}),
    st.lists(st.floats(), max_size=8),
    st.lists(st.lists(st.floats(), max_size=7), max_size=4),
)

json_like = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=5)
    ),
    max_leaves=20,
)


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every field path in a wire document (map keys and list indices), nested ones too."""
    out = [prefix] if prefix else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:3]):
            out += _paths(v, (*prefix, i))
    return out


def _replace(doc: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(doc, dict):
        return {**doc, head: _replace(doc[head], rest, value)}
    out = list(doc)
    out[head] = _replace(out[head], rest, value)
    return out


def _check_invariants(kind: str, m: Any) -> None:
    """What a subscriber may rely on in a decoded message."""

    def finite(*xs: float) -> None:
        assert all(math.isfinite(float(x)) for x in xs), xs

    if kind == "detections":
        assert m.boxes.ndim == 2 and m.boxes.shape[1] == 6 and np.isfinite(m.boxes).all()
        assert m.size[0] >= 1 and m.size[1] >= 1 and m.t >= 0 and m.seq >= 0
    elif kind == "tracks":
        finite(m.t, m.horizon_s)
        for tr in m.tracks:
            finite(*tr.xy, tr.speed, tr.heading)
            for h in tr.hyps:
                assert h.future.shape[1] == 2 and np.isfinite(h.future).all()
                assert 0.0 <= h.w <= 1.0
    elif kind == "collision":
        finite(m.t, m.p, *m.at, m.in_s)
        assert 0.0 <= m.p <= 1.0 and 0 <= m.n_col <= m.n_comb
    else:
        assert all(isinstance(v, int) and v >= 0 for v in m.counts.values())
        assert all(isinstance(v, str) for v in (*m.cams.values(), *m.info.values()))


def _decode(kind: str, payload: bytes) -> Any:
    decode, _ = DECODERS[kind]
    try:
        msg = decode(payload)
    except MessageError as e:
        assert e.field, "a rejection names the field"
        return None
    _check_invariants(kind, msg)
    return msg


@settings(max_examples=400, deadline=None)
@given(
    st.sampled_from(sorted(DECODERS)),
    st.one_of(st.binary(max_size=300), json_like.map(lambda x: msgpack.packb(x))),
)
def test_garbage_is_rejected_with_a_message_error(kind: str, payload: bytes) -> None:
    assert _decode(kind, payload) is None or kind == "status"


@settings(max_examples=600, deadline=None)
@given(st.sampled_from(sorted(DECODERS)), st.data())
def test_valid_messages_with_a_field_replaced_decode_or_are_rejected(kind: str, data: Any) -> None:
    _, sample = DECODERS[kind]
    doc = sample.to_wire()
    path = data.draw(st.sampled_from(_paths(doc)), label="field")
    value = data.draw(nasty, label="value")
    _decode(kind, msgpack.packb(_replace(doc, path, value), use_bin_type=True))


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(sorted(DECODERS)),
    st.one_of(st.integers(-(2**63), 2**64 - 1), st.text(max_size=3), st.none()),
)
def test_a_wrong_version_is_rejected_by_its_field(kind: str, v: Any) -> None:
    _, sample = DECODERS[kind]
    doc = {**sample.to_wire(), "v": v}
    if v == 1:
        return
    with pytest.raises(MessageError) as e:
        DECODERS[kind][0](msgpack.packb(doc))
    assert e.value.field == "v"


@pytest.mark.parametrize("kind", sorted(DECODERS))
def test_a_valid_message_decodes_to_itself(kind: str) -> None:
    decode, sample = DECODERS[kind]
    assert encode(decode(encode(sample))) == encode(sample)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_the_collision_stage_never_fails_on_a_decoded_tracks_message(data: Any) -> None:
    """Whatever passes decode_tracks, the collision service can assess."""
    doc = TRK.to_wire()
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(_paths(doc)))
        doc = _replace(doc, path, data.draw(nasty | json_like))
    msg = _decode("tracks", msgpack.packb(doc, use_bin_type=True))
    if msg is None:
        return
    out, _ = CollisionStage(CollisionConfig(), lambda xy: "z1").step(msg)
    for m in out:
        _decode("collision", encode(m))  # what it publishes decodes again


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=80))
def test_history_parameters_are_parsed_or_rejected_with_a_value_error(text: str) -> None:
    try:
        params = parse_history_parameters(selector_parameters(text))
    except ValueError as e:
        assert str(e)
        return
    assert set(params) <= {"since", "until", "pair", "limit"}
    if "limit" in params:
        assert params["limit"] >= 1
