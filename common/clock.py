"""Camera clocks measured against the tracker's, from the messages themselves.

Each detector stamps a frame's capture time ``t`` and the time it sent the message ``sent``,
both by its own host's clock; the tracker notes when the message arrived by its clock. With
that host's clock ``o`` seconds ahead of the tracker's, ``sent - arrived = o - transit``; the
transit over a network is short and never negative, so the largest ``sent - arrived`` of the
last ``window_s`` is ``o`` less the window's shortest transit (a millisecond or so on a LAN).
That is the camera's measured offset. Unlike a comparison of capture and arrival times, it does
not mistake a slow detector (inference, a queue) for a clock that runs behind.

The window is five seconds: on a busy host every message of a second can wait tens of
milliseconds for the tracker's thread, which a one-second window takes for a camera clock that
far behind (and moves its frames between slots); one quick message in five seconds is enough.

A frame's capture time on the tracker's clock is then ``t - offset``. Offsets within
``deadband_s`` are left alone (NTP-synchronised hosts, transit jitter), so a site whose clocks
agree sees its capture times unchanged. In a camera's first ``warmup_s`` (at first, or after a
silence longer than the window, as when its detector restarts) the window holds a handful of
messages, all of which may have waited while a busy host started its processes together; then
only offsets beyond ``warmup_deadband_s`` (0.1 s) are corrected: a clock off by more is
corrected at once, and a 25 ms wait at start-up is not taken for a clock behind (which would
move frames half a slot).
Offsets beyond ``max_offset_s`` are not corrected: such a camera is *flagged* and its frames
should not be used until its host's clock is fixed. A clock that drifts ahead is followed at
once, one that drifts behind within the window. A clock set back (by more than ``setback_s``
for every message of ``setback_window_s``: far more than a message waits) is measured afresh
from those messages, so a host whose clock is set right is used again within a second.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

__all__ = ["TIME_SLACK_S", "CameraClocks", "ClockConfig"]

# A capture time on an epoch clock (1.7e9 s) carries float rounding of ~2e-7 s, so the time
# between two frames that a setting names exactly (max_missed_s 0.5: ten frames at 20 fps)
# comes out a little over or under it at random. Comparisons of such a difference with a
# setting allow this much: the same frames count on an epoch clock as from 0 (vtwin eval).
TIME_SLACK_S = 1e-3


@dataclass(frozen=True)
class ClockConfig:
    """How a camera's clock offset is measured and when it is corrected or flagged."""

    window_s: float = 5.0  # the offset is measured over the messages of the last 5 s
    deadband_s: float = 0.02  # offsets within this are left alone
    max_offset_s: float = 1.0  # beyond this a camera is flagged, not corrected
    setback_s: float = 0.25  # a whole setback_window_s this far below: the clock was set back
    setback_window_s: float = 1.0
    warmup_s: float = 1.0  # a camera's first second (or after window_s of silence): the
    # wider deadband below
    warmup_deadband_s: float = 0.1

    def __post_init__(self) -> None:
        if not self.window_s > 0:
            raise ValueError(f"window_s must be > 0, got {self.window_s!r}")
        if not 0 < self.setback_window_s <= self.window_s or not self.setback_s > 0:
            raise ValueError(
                "need setback_s > 0 and 0 < setback_window_s <= window_s, got "
                f"{self.setback_s!r} and {self.setback_window_s!r}"
            )
        if not 0 <= self.warmup_s or not self.deadband_s <= self.warmup_deadband_s:
            raise ValueError(
                "need warmup_s >= 0 and deadband_s <= warmup_deadband_s, got "
                f"{self.warmup_s!r} and {self.warmup_deadband_s!r}"
            )
        if not 0 <= self.deadband_s < self.max_offset_s:
            raise ValueError(
                f"need 0 <= deadband_s < max_offset_s, got {self.deadband_s!r} and "
                f"{self.max_offset_s!r}"
            )


class CameraClocks:
    """Per camera, the measured offset of its clock from ours (see the module docstring)."""

    def __init__(self, config: ClockConfig | None = None) -> None:
        self.config = config or ClockConfig()
        # Per camera, (arrived, sent - arrived) of the window, sent - arrived decreasing from
        # the left: the window's largest is the first (a sliding-window maximum).
        self._window: dict[str, deque[tuple[float, float]]] = {}
        self._recent: dict[str, deque[tuple[float, float]]] = {}  # the same, setback_window_s
        self._since: dict[str, float] = {}  # first arrival since the camera was silent

    @staticmethod
    def _push(q: deque[tuple[float, float]], arrived: float, d: float, window_s: float) -> None:
        while q and q[-1][1] <= d:
            q.pop()
        q.append((arrived, d))
        while q[0][0] < arrived - window_s:
            q.popleft()

    def observe(self, cam: str, sent: float, arrived: float) -> bool:
        """A message of ``cam`` sent at ``sent`` (its clock) arrived at ``arrived`` (ours);
        messages are observed in the order they arrived. True when this message flagged the
        camera or took its flag away."""
        was, cfg = self.flagged(cam), self.config
        q = self._window.setdefault(cam, deque())
        recent = self._recent.setdefault(cam, deque())
        d = sent - arrived
        # Heard afresh after a silence the window no longer covers (a detector restarted);
        # the window's last entry is always its newest message.
        if not q or arrived - q[-1][0] > cfg.window_s:
            self._since[cam] = arrived
        self._push(q, arrived, d, cfg.window_s)
        self._push(recent, arrived, d, cfg.setback_window_s)
        # Set back: every message of the short window far below the long window's largest.
        if recent[0][1] < q[0][1] - cfg.setback_s:
            self._window[cam] = deque(recent)
        return self.flagged(cam) != was

    def offset(self, cam: str) -> float | None:
        """How far ``cam``'s clock is ahead of ours, seconds (negative: behind); None until a
        message of it that says when it was sent has arrived."""
        q = self._window.get(cam)
        return q[0][1] if q else None

    def offsets(self) -> dict[str, float]:
        return {cam: q[0][1] for cam, q in self._window.items() if q}

    def flagged(self, cam: str) -> bool:
        """Offset too large to correct."""
        o = self.offset(cam)
        return o is not None and abs(o) > self.config.max_offset_s

    def correct(self, cam: str, t: float) -> float | None:
        """Capture time ``t`` by ``cam``'s clock on ours; ``t`` itself while its offset is
        unknown or within the deadband (the wider one in its first ``warmup_s``); None while
        the camera is flagged."""
        o, cfg = self.offset(cam), self.config
        if o is None:
            return t
        if abs(o) > cfg.max_offset_s:
            return None
        heard_s = self._window[cam][-1][0] - self._since[cam]
        if abs(o) <= (cfg.deadband_s if heard_s >= cfg.warmup_s else cfg.warmup_deadband_s):
            return t
        return t - o
