"""Camera clocks measured against the tracker's, from the messages themselves.

Each detector stamps a frame's capture time ``t`` and the time it sent the message ``sent``,
both by its own host's clock; the tracker notes when the message arrived by its clock. With
that host's clock ``o`` seconds ahead of the tracker's, ``sent - arrived = o - transit``; the
transit over a network is short and never negative, so the largest ``sent - arrived`` of the
last ``window_s`` is ``o`` less the window's shortest transit (a millisecond or so on a LAN).
That is the camera's measured offset. Unlike a comparison of capture and arrival times, it does
not mistake a slow detector (inference, a queue) for a clock that runs behind.

A frame's capture time on the tracker's clock is then ``t - offset``. Offsets within
``deadband_s`` are left alone (NTP-synchronised hosts, transit jitter: a frame lands in the
same 50 ms slot either way), so a site whose clocks agree sees its capture times unchanged.
Offsets beyond ``max_offset_s`` are not corrected: such a camera is *flagged* and its frames
should not be used until its host's clock is fixed. A clock that drifts is followed within the
window; one that is set right again is forgotten within it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

__all__ = ["CameraClocks", "ClockConfig"]


@dataclass(frozen=True)
class ClockConfig:
    """How a camera's clock offset is measured and when it is corrected or flagged."""

    window_s: float = 1.0  # the offset is measured over the messages of the last second
    deadband_s: float = 0.02  # offsets within this are left alone
    max_offset_s: float = 1.0  # beyond this a camera is flagged, not corrected

    def __post_init__(self) -> None:
        if not self.window_s > 0:
            raise ValueError(f"window_s must be > 0, got {self.window_s!r}")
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

    def observe(self, cam: str, sent: float, arrived: float) -> bool:
        """A message of ``cam`` sent at ``sent`` (its clock) arrived at ``arrived`` (ours);
        messages are observed in the order they arrived. True when this message flagged the
        camera or took its flag away."""
        was = self.flagged(cam)
        q = self._window.setdefault(cam, deque())
        d = sent - arrived
        while q and q[-1][1] <= d:
            q.pop()
        q.append((arrived, d))
        while q[0][0] < arrived - self.config.window_s:
            q.popleft()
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
        unknown or within the deadband; None while the camera is flagged."""
        o = self.offset(cam)
        if o is None or abs(o) <= self.config.deadband_s:
            return t
        if abs(o) > self.config.max_offset_s:
            return None
        return t - o
