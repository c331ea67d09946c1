"""Wire contracts, version 1: dataclasses, msgpack codec and validation in one place.

Every payload is a msgpack map with ``"v": 1``. Decoding checks every field's type, finiteness,
range and size and raises :class:`MessageError` naming the field, so a subscriber can count and
log the reason and carry on. Times are capture times (seconds, Unix epoch); world coordinates
are metres in the site frame; boxes are pixels.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import msgpack
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "MAX_BOXES",
    "MAX_FUTURE",
    "MAX_HYPS",
    "MAX_TRACKS",
    "WIRE_VERSION",
    "CollisionMessage",
    "DetectionsMessage",
    "HypothesisMessage",
    "MessageError",
    "SignalMessage",
    "StatusMessage",
    "TrackMessage",
    "TracksMessage",
    "decode_collision",
    "decode_detections",
    "decode_signal",
    "decode_status",
    "decode_tracks",
    "encode",
]

WIRE_VERSION = 1
MAX_BOXES = 4096
MAX_TRACKS = 4096
MAX_HYPS = 64
MAX_FUTURE = 1024
MAX_STR = 128
MAX_PAYLOAD = 16 * 1024 * 1024

FloatArray = NDArray[np.float64]


class MessageError(ValueError):
    """A payload that breaks the contract; ``field`` names the offending field."""

    def __init__(self, field_name: str, problem: str) -> None:
        super().__init__(f"{field_name}: {problem}")
        self.field = field_name
        self.problem = problem


# ---- messages ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DetectionsMessage:
    """``vtwin/<site>/cam/<cam>/detections``: one frame's boxes.

    Attributes:
        cam: camera id.
        seq: frame sequence number, >= 0.
        t: capture time, seconds.
        size: image ``(width, height)`` in pixels.
        boxes: ``(M, 6) float64`` rows ``x1, y1, x2, y2, score, cls`` in pixels.

    Optional within v1 (old decoders ignore them):
        sent: when the message was sent, by the same clock as ``t`` (the detector host's):
            the tracker measures that clock's offset from its own with it.
        classes: the model's name of each class index in ``boxes`` (``car``, ``van``,
            ``bus``, COCO's ``truck``...): fusion places a long vehicle's centre further from
            its box than a car's. On the wire a map from the index as a decimal string.
    """

    cam: str
    seq: int
    t: float
    size: tuple[int, int]
    boxes: FloatArray = field(default_factory=lambda: np.zeros((0, 6)))
    sent: float | None = None
    classes: dict[int, str] | None = None

    def __post_init__(self) -> None:
        b = np.asarray(self.boxes, dtype=np.float64)
        if b.size == 0:
            b = b.reshape(0, 6)
        if b.ndim != 2 or b.shape[1] != 6:
            raise ValueError(f"boxes must have shape (M, 6), got {b.shape}")
        object.__setattr__(self, "boxes", b)

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": WIRE_VERSION,
            "cam": self.cam,
            "seq": self.seq,
            "t": self.t,
            "size": list(self.size),
            "boxes": self.boxes.tolist(),
            **({} if self.sent is None else {"sent": self.sent}),
            **(
                {}
                if self.classes is None
                else {"classes": {str(k): v for k, v in self.classes.items()}}
            ),
        }


@dataclass(frozen=True)
class HypothesisMessage:
    """One path hypothesis of a track: the path, the index on it now, future points ``(N, 2)``
    and its weight ``w`` (share of its vehicle; the hypotheses of a track sum to 1).

    Optional within v1 (old senders leave them out, old decoders ignore them): ``s`` arc length
    along the path now (m), ``v`` speed along it (m/s), ``a`` the acceleration the forecast
    follows (m/s^2); the rules of the road need them (:mod:`vtwin.common.risk`)."""

    path: str
    index: int
    future: FloatArray
    w: float = 1.0
    s: float | None = None
    v: float | None = None
    a: float | None = None

    def __post_init__(self) -> None:
        f = np.asarray(self.future, dtype=np.float64)
        if f.size == 0:
            f = f.reshape(0, 2)
        if f.ndim != 2 or f.shape[1] != 2:
            raise ValueError(f"future must have shape (N, 2), got {f.shape}")
        object.__setattr__(self, "future", f)

    def to_wire(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "path": self.path,
            "index": self.index,
            "w": self.w,
            "future": self.future.tolist(),
        }
        for key in ("s", "v", "a"):
            value = getattr(self, key)
            if value is not None:
                out[key] = value
        return out


@dataclass(frozen=True)
class TrackMessage:
    """One fused track: position (m), speed (m/s), heading (rad, CCW from +x), cameras, hyps."""

    id: int
    xy: tuple[float, float]
    speed: float
    heading: float
    cams: tuple[str, ...] = ()
    hyps: tuple[HypothesisMessage, ...] = ()

    def to_wire(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "xy": list(self.xy),
            "speed": self.speed,
            "heading": self.heading,
            "cams": list(self.cams),
            "hyps": [h.to_wire() for h in self.hyps],
        }


@dataclass(frozen=True)
class TracksMessage:
    """``vtwin/<site>/tracks``: all tracks at one tick; futures evenly spaced over ``horizon_s``."""

    seq: int
    t: float
    horizon_s: float
    tracks: tuple[TrackMessage, ...] = ()

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": WIRE_VERSION,
            "seq": self.seq,
            "t": self.t,
            "horizon_s": self.horizon_s,
            "tracks": [tr.to_wire() for tr in self.tracks],
        }


@dataclass(frozen=True)
class CollisionMessage:
    """``vtwin/<site>/zone/<zone>/collision``: the risk for one vehicle pair.

    Attributes:
        t: capture time of the tick it was computed on.
        ids: the pair of track ids, smaller first.
        p: probability in [0, 1] (0 once, when a risk clears).
        n_comb, n_col: hypothesis combinations evaluated / colliding.
        paths: path of each vehicle in the earliest colliding combination.
        at: predicted meeting point, metres.
        in_s: seconds until the meeting.
        zone: zone id the meeting point lies in.

    Optional within v1 (old decoders ignore them; None when the sender does not know):
        kind: ``crossing``, ``merging`` or ``rear-end``.
        yields: the track id that must yield or stop.
        alarm: the collision service's alarm rule says this pair is an alarm now.
    """

    t: float
    ids: tuple[int, int]
    p: float
    n_comb: int
    n_col: int
    paths: tuple[str, str]
    at: tuple[float, float]
    in_s: float
    zone: str
    kind: str | None = None
    yields: int | None = None
    alarm: bool | None = None

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": WIRE_VERSION,
            "t": self.t,
            "ids": list(self.ids),
            "p": self.p,
            "n_comb": self.n_comb,
            "n_col": self.n_col,
            "paths": list(self.paths),
            "at": list(self.at),
            "in_s": self.in_s,
            "zone": self.zone,
            **{
                k: getattr(self, k)
                for k in ("kind", "yields", "alarm")
                if getattr(self, k) is not None
            },
        }


@dataclass(frozen=True)
class StatusMessage:
    """``vtwin/<site>/status``: a service's health, published about once a second.

    Attributes:
        t: wall time, seconds.
        service: ``tracker``, ``collision``, ``logger`` ...
        instance: which process of that service.
        cams: per camera id, ``"up"``, ``"waiting"`` (alive, no frame yet), ``"stalled"``
            (alive, frames stopped) or ``"down"`` (the tracker's view; a detector reports its
            own camera).
        counts: counters (received, dropped, late, rejected, published, stored, ...).
        info: short free-form facts (last error, version).

    Optional within v1 (old decoders ignore it):
        offsets: per camera id, how far its host's clock is ahead of the tracker's, seconds
            (negative: behind), as the tracker measures it.
    """

    t: float
    service: str
    instance: str
    cams: dict[str, str] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    info: dict[str, str] = field(default_factory=dict)
    offsets: dict[str, float] = field(default_factory=dict)

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": WIRE_VERSION,
            "t": self.t,
            "service": self.service,
            "instance": self.instance,
            "cams": dict(self.cams),
            "counts": dict(self.counts),
            "info": dict(self.info),
            **({"offsets": dict(self.offsets)} if self.offsets else {}),
        }


@dataclass(frozen=True)
class SignalMessage:
    """``vtwin/<site>/signal/<tls>``: a traffic light's state, as its controller reports it.

    Attributes:
        t: capture time of the state (seconds, Unix epoch, the detectors' clock).
        tls: the traffic light's id (as the site's rules name it).
        state: one letter per link index, SUMO's letters (``G`` protected green, ``g`` green
            that yields, ``y`` yellow, ``r`` red, ``o``/``O`` off).
        next_change_s: seconds until the state changes, when the controller knows.
    """

    t: float
    tls: str
    state: str
    next_change_s: float | None = None

    def to_wire(self) -> dict[str, Any]:
        out: dict[str, Any] = {"v": WIRE_VERSION, "t": self.t, "tls": self.tls, "state": self.state}
        if self.next_change_s is not None:
            out["next_change_s"] = self.next_change_s
        return out


Message = DetectionsMessage | TracksMessage | CollisionMessage | StatusMessage | SignalMessage


def encode(msg: Message) -> bytes:
    """msgpack bytes of a message."""
    return bytes(msgpack.packb(msg.to_wire(), use_bin_type=True))


# ---- validation helpers -----------------------------------------------------------------------

T = TypeVar("T")


def _get(d: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise MessageError(f"{where}{key}", "missing")
    return d[key]


def _num(v: Any, name: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise MessageError(name, f"must be a number, got {type(v).__name__}")
    x = float(v)
    if not math.isfinite(x):
        raise MessageError(name, f"must be finite, got {x!r}")
    if not lo <= x <= hi:
        raise MessageError(name, f"must be in [{lo}, {hi}], got {x!r}")
    return x


def _int(v: Any, name: str, lo: int = 0, hi: int = 2**63 - 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError(name, f"must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise MessageError(name, f"must be in [{lo}, {hi}], got {v!r}")
    return v


def _str(v: Any, name: str) -> str:
    if not isinstance(v, str) or not v or len(v) > MAX_STR:
        raise MessageError(name, f"must be a non-empty string of at most {MAX_STR} characters")
    return v


def _bool(v: Any, name: str) -> bool:
    if not isinstance(v, bool):
        raise MessageError(name, f"must be true or false, got {type(v).__name__}")
    return v


def _list(v: Any, name: str, max_len: int, exact: int | None = None) -> list[Any]:
    if not isinstance(v, list | tuple):
        raise MessageError(name, f"must be a list, got {type(v).__name__}")
    if len(v) > max_len:
        raise MessageError(name, f"has {len(v)} items, at most {max_len} allowed")
    if exact is not None and len(v) != exact:
        raise MessageError(name, f"must have {exact} items, got {len(v)}")
    return list(v)


_NUMBER_TYPES = frozenset({int, float})


def _rows_at_once(rows: list[Any], cols: int) -> FloatArray | None:
    """Fast path (a tracks message holds thousands of numbers): rows that are all lists of
    ``cols`` plain ints and floats (never bools), all finite, checked in C; None for anything
    else, which is then looked at element by element, for the error that names it."""
    if (
        set(map(type, rows)) == {list}
        and set(map(len, rows)) == {cols}
        and set(map(type, itertools.chain.from_iterable(rows))) <= _NUMBER_TYPES
    ):
        arr = np.asarray(rows, dtype=np.float64)
        if np.isfinite(arr).all():
            return arr
    return None


def _matrix(v: Any, name: str, cols: int, max_rows: int) -> FloatArray:
    rows = _list(v, name, max_rows)
    if not rows:
        return np.zeros((0, cols))
    arr = _rows_at_once(rows, cols)
    if arr is not None:
        return arr
    for k, row in enumerate(rows):
        r = _list(row, f"{name}[{k}]", cols, exact=cols)
        for j, x in enumerate(r):
            if isinstance(x, bool) or not isinstance(x, int | float):
                raise MessageError(f"{name}[{k}][{j}]", f"must be a number, got {type(x).__name__}")
    arr = np.asarray(rows, dtype=np.float64)
    bad = ~np.isfinite(arr)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        raise MessageError(f"{name}[{k}][{j}]", "must be finite")
    return arr


def _unpack(payload: bytes, kind: str) -> Mapping[str, Any]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise MessageError("payload", f"must be bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD:
        raise MessageError("payload", f"{len(payload)} bytes exceeds {MAX_PAYLOAD}")
    try:
        d = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise MessageError("payload", f"not valid msgpack ({type(exc).__name__})") from None
    if not isinstance(d, dict):
        raise MessageError("payload", f"must be a map, got {type(d).__name__}")
    v = d.get("v")
    if v != WIRE_VERSION:
        raise MessageError("v", f"unsupported version {v!r}, expected {WIRE_VERSION} ({kind})")
    return d


def _decoder(kind: str, build: Callable[[Mapping[str, Any]], T]) -> Callable[[bytes], T]:
    def decode(payload: bytes) -> T:
        d = _unpack(payload, kind)
        try:
            return build(d)
        except MessageError:
            raise
        except (TypeError, ValueError, OverflowError) as exc:
            raise MessageError(kind, str(exc)) from None

    decode.__doc__ = f"Decode and validate a {kind} payload; raises :class:`MessageError`."
    return decode


def _build_detections(d: Mapping[str, Any]) -> DetectionsMessage:
    size = _list(_get(d, "size", ""), "size", 2, exact=2)
    boxes = _matrix(_get(d, "boxes", ""), "boxes", 6, MAX_BOXES)
    if len(boxes) and np.any(boxes[:, 2] < boxes[:, 0]) | np.any(boxes[:, 3] < boxes[:, 1]):
        raise MessageError("boxes", "x2 < x1 or y2 < y1")
    return DetectionsMessage(
        cam=_str(_get(d, "cam", ""), "cam"),
        seq=_int(_get(d, "seq", ""), "seq"),
        t=_num(_get(d, "t", ""), "t", 0.0),
        size=(_int(size[0], "size[0]", 1, 65536), _int(size[1], "size[1]", 1, 65536)),
        boxes=boxes,
        sent=None if d.get("sent") is None else _num(d["sent"], "sent", 0.0),
        classes=None if d.get("classes") is None else _class_names(d["classes"]),
    )


def _class_names(v: Any) -> dict[int, str]:
    names = _str_map(v, "classes", _str)
    out = {}
    for k, name in names.items():
        if not (k.isascii() and k.isdigit()) or len(k) > 9:
            raise MessageError("classes", f"keys must be class indices (0, 1, ...), got {k!r}")
        out[int(k)] = name
    return out


def _build_hyp(h: Any, where: str, future: FloatArray | None = None) -> HypothesisMessage:
    """``future``: its points already checked (:func:`_futures_at_once`)."""
    if not isinstance(h, dict):
        raise MessageError(where, "must be a map")
    if future is None:
        future = _matrix(_get(h, "future", f"{where}."), f"{where}.future", 2, MAX_FUTURE)
    return HypothesisMessage(
        path=_str(_get(h, "path", f"{where}."), f"{where}.path"),
        index=_int(_get(h, "index", f"{where}."), f"{where}.index"),
        future=future,
        # Optional (added within v1): a hypothesis without a weight has weight 1, shared out.
        w=_num(h.get("w", 1.0), f"{where}.w", 0.0, 1.0),
        s=None if h.get("s") is None else _num(h["s"], f"{where}.s"),
        v=None if h.get("v") is None else _num(h["v"], f"{where}.v", 0.0),
        a=None if h.get("a") is None else _num(h["a"], f"{where}.a"),
    )


def _futures_at_once(tracks: list[Any]) -> Iterator[FloatArray] | None:
    """Every hypothesis's future of a tracks message, checked and converted in one go (a
    message holds thousands of points: one pass in C, not one per hypothesis), in message
    order; None where anything is not as a well-formed message has it, and the hypotheses are
    then checked one by one, for the error that names the field."""
    try:
        futs = [h["future"] for tr in tracks for h in tr["hyps"]]
    except (TypeError, KeyError, IndexError):
        return None
    if not futs:
        return iter(())
    n = len(futs[0]) if isinstance(futs[0], list) else 0
    if set(map(type, futs)) != {list} or not 1 <= n <= MAX_FUTURE or set(map(len, futs)) != {n}:
        return None
    arr = _rows_at_once(list(itertools.chain.from_iterable(futs)), 2)
    return None if arr is None else iter(arr.reshape(len(futs), n, 2))


def _build_track(tr: Any, where: str, futures: Iterator[FloatArray] | None = None) -> TrackMessage:
    if not isinstance(tr, dict):
        raise MessageError(where, "must be a map")
    xy = _list(_get(tr, "xy", f"{where}."), f"{where}.xy", 2, exact=2)
    cams = _list(_get(tr, "cams", f"{where}."), f"{where}.cams", 256)
    hyps = _list(_get(tr, "hyps", f"{where}."), f"{where}.hyps", MAX_HYPS)
    return TrackMessage(
        id=_int(_get(tr, "id", f"{where}."), f"{where}.id"),
        xy=(_num(xy[0], f"{where}.xy[0]"), _num(xy[1], f"{where}.xy[1]")),
        speed=_num(_get(tr, "speed", f"{where}."), f"{where}.speed", 0.0),
        heading=_num(_get(tr, "heading", f"{where}."), f"{where}.heading"),
        cams=tuple(_str(c, f"{where}.cams[{k}]") for k, c in enumerate(cams)),
        hyps=tuple(
            _build_hyp(h, f"{where}.hyps[{k}]", None if futures is None else next(futures))
            for k, h in enumerate(hyps)
        ),
    )


def _build_tracks(d: Mapping[str, Any]) -> TracksMessage:
    tracks = _list(_get(d, "tracks", ""), "tracks", MAX_TRACKS)
    futures = _futures_at_once(tracks)
    msg = TracksMessage(
        seq=_int(_get(d, "seq", ""), "seq"),
        t=_num(_get(d, "t", ""), "t", 0.0),
        horizon_s=_num(_get(d, "horizon_s", ""), "horizon_s", 0.0, 3600.0),
        tracks=tuple(_build_track(tr, f"tracks[{k}]", futures) for k, tr in enumerate(tracks)),
    )
    # Futures are evenly spaced over horizon_s: one point count for the whole message.
    n = None
    for k, tr in enumerate(msg.tracks):
        for j, h in enumerate(tr.hyps):
            where = f"tracks[{k}].hyps[{j}].future"
            if len(h.future) < 1:
                raise MessageError(where, "must have at least 1 point")
            if n is None:
                n = len(h.future)
            elif len(h.future) != n:
                raise MessageError(
                    where, f"has {len(h.future)} points, the message's first hypothesis {n}"
                )
    if n is not None and n >= 2 and not msg.horizon_s > 0:
        raise MessageError("horizon_s", f"must be > 0 for futures of {n} points")
    return msg


def _build_collision(d: Mapping[str, Any]) -> CollisionMessage:
    ids = _list(_get(d, "ids", ""), "ids", 2, exact=2)
    paths = _list(_get(d, "paths", ""), "paths", 2, exact=2)
    at = _list(_get(d, "at", ""), "at", 2, exact=2)
    n_comb = _int(_get(d, "n_comb", ""), "n_comb")
    n_col = _int(_get(d, "n_col", ""), "n_col", 0, n_comb)
    return CollisionMessage(
        t=_num(_get(d, "t", ""), "t", 0.0),
        ids=(_int(ids[0], "ids[0]"), _int(ids[1], "ids[1]")),
        p=_num(_get(d, "p", ""), "p", 0.0, 1.0),
        n_comb=n_comb,
        n_col=n_col,
        paths=(_str(paths[0], "paths[0]"), _str(paths[1], "paths[1]")),
        at=(_num(at[0], "at[0]"), _num(at[1], "at[1]")),
        in_s=_num(_get(d, "in_s", ""), "in_s", 0.0),
        zone=_str(_get(d, "zone", ""), "zone"),
        kind=None if d.get("kind") is None else _str(d["kind"], "kind"),
        yields=None if d.get("yields") is None else _int(d["yields"], "yields"),
        alarm=None if d.get("alarm") is None else _bool(d["alarm"], "alarm"),
    )


decode_detections = _decoder("detections", _build_detections)
decode_tracks = _decoder("tracks", _build_tracks)


def _str_map(v: Any, name: str, value: Callable[[Any, str], T]) -> dict[str, T]:
    if not isinstance(v, dict):
        raise MessageError(name, "must be a map")
    if len(v) > 4096:
        raise MessageError(name, f"has {len(v)} entries, at most 4096 allowed")
    return {_str(k, f"{name} key"): value(x, f"{name}[{k!r}]") for k, x in v.items()}


def _build_status(d: Mapping[str, Any]) -> StatusMessage:
    return StatusMessage(
        t=_num(_get(d, "t", ""), "t", 0.0),
        service=_str(_get(d, "service", ""), "service"),
        instance=_str(_get(d, "instance", ""), "instance"),
        cams=_str_map(d.get("cams", {}), "cams", _str),
        counts=_str_map(d.get("counts", {}), "counts", lambda x, n: _int(x, n, 0)),
        info=_str_map(d.get("info", {}), "info", _str),
        offsets=_str_map(d.get("offsets", {}), "offsets", _num),
    )


SIGNAL_LETTERS = frozenset("rRyYgGuoOs")


def _build_signal(d: Mapping[str, Any]) -> SignalMessage:
    state = _str(_get(d, "state", ""), "state")
    if not state or len(state) > 1024:
        raise MessageError("state", f"must have 1 to 1024 letters, got {len(state)}")
    bad = sorted(set(state) - SIGNAL_LETTERS)
    if bad:
        raise MessageError("state", f"unknown signal letters {bad} (known: rygGuoOs and RY)")
    nxt = d.get("next_change_s")
    return SignalMessage(
        t=_num(_get(d, "t", ""), "t", 0.0),
        tls=_str(_get(d, "tls", ""), "tls"),
        state=state,
        next_change_s=None if nxt is None else _num(nxt, "next_change_s", 0.0),
    )


decode_collision = _decoder("collision", _build_collision)
decode_signal = _decoder("signal", _build_signal)
decode_status = _decoder("status", _build_status)
