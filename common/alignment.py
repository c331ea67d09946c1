"""Time alignment of frames from several cameras into ticks, with a bounded wait.

Cameras are not synchronised: each sends frames stamped with its own capture time. Frames are
put in *slots* of ``period_s`` by capture time (slot ``k`` holds ``t`` in
``[(k - 0.5) period, (k + 0.5) period)``). A slot is emitted as one tick when every live camera
has sent a frame of that slot or a later one (a camera's frames arrive in time order), or
when ``max_wait_s`` of wall time has passed since the slot's first frame arrived; whichever
comes first. A frame for a slot already emitted is *late*: it is counted and dropped, never
waited for. Wall time is passed in, so this module does no I/O and tests need no clock.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

__all__ = ["AlignConfig", "FrameAligner", "FrameRates", "Tick"]

P = TypeVar("P")


@dataclass(frozen=True)
class AlignConfig:
    """Slot length and how long a slot waits for the slowest live camera."""

    period_s: float = 0.05  # one frame per camera per slot at 20 fps
    max_wait_s: float = 0.1
    max_pending: int = 64  # slots held at most; the oldest is emitted when more arrive

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ValueError(f"period_s must be > 0, got {self.period_s!r}")
        if not self.max_wait_s >= 0:
            raise ValueError(f"max_wait_s must be >= 0, got {self.max_wait_s!r}")
        if self.max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {self.max_pending!r}")


@dataclass
class Tick(Generic[P]):
    """The frames of one slot: per camera, its capture time and payload."""

    slot: int
    t: float  # earliest capture time in the slot
    frames: dict[str, tuple[float, P]]
    timed_out: bool = False  # emitted on the wait limit, not because every camera had sent


@dataclass
class _Slot(Generic[P]):
    first_wall: float
    frames: dict[str, tuple[float, P]] = field(default_factory=dict)


class FrameAligner(Generic[P]):
    """Groups camera frames into ticks (see the module docstring)."""

    def __init__(self, config: AlignConfig | None = None) -> None:
        self.config = config or AlignConfig()
        self._slots: dict[int, _Slot[P]] = {}
        self._newest: dict[str, int] = {}  # per camera, the latest slot it sent
        self._live: set[str] = set()
        self.emitted_upto: int | None = None
        self.late = 0
        self.replaced = 0
        self.stale = 0
        self.timed_out = 0
        self.complete = 0

    def slot_of(self, t: float) -> int:
        return int(math.floor(t / self.config.period_s + 0.5))

    def set_live(self, cameras: Iterable[str]) -> None:
        """The cameras to wait for (others' frames are still used when they come)."""
        self._live = set(cameras)

    def add(self, cam: str, t: float, payload: P, now: float) -> bool:
        """Add a frame; False if its slot was already emitted (counted ``late``) or the slot
        holds this camera's frame of that time or a newer one (counted ``stale``)."""
        k = self.slot_of(t)
        if self.emitted_upto is not None and k <= self.emitted_upto:
            self.late += 1
            return False
        slot = self._slots.get(k)
        if slot is None:
            slot = self._slots[k] = _Slot(now)
        held = slot.frames.get(cam)
        if held is not None:
            if t <= held[0]:
                # The same frame again (a flaky link, a replay) or an older one overtaken on
                # the way: the slot keeps the newer frame it has.
                self.stale += 1
                return False
            self.replaced += 1  # a camera faster than the tick rate: keep its newest frame
        slot.frames[cam] = (t, payload)
        self._newest[cam] = max(self._newest.get(cam, k), k)
        return True

    def ready(self, now: float) -> list[Tick[P]]:
        """Ticks that may be emitted now, in time order."""
        out: list[Tick[P]] = []
        while self._slots:
            k = min(self._slots)
            slot = self._slots[k]
            complete = all(self._newest.get(c, -(2**62)) >= k for c in self._live)
            waited = now - slot.first_wall >= self.config.max_wait_s
            overflow = len(self._slots) > self.config.max_pending
            if not (complete or waited or overflow):
                break
            del self._slots[k]
            self.emitted_upto = k
            if complete:
                self.complete += 1
            else:
                self.timed_out += 1
            t = min(f[0] for f in slot.frames.values())
            out.append(Tick(k, t, dict(slot.frames), timed_out=not complete))
        return out

    def next_deadline(self) -> float | None:
        """Wall time at which the oldest pending slot times out, if any."""
        if not self._slots:
            return None
        return self._slots[min(self._slots)].first_wall + self.config.max_wait_s

    def flush(self) -> list[Tick[P]]:
        """Every pending slot, as at the end of a replay."""
        return self.ready(math.inf)


class FrameRates:
    """Each camera's frame rate, measured from its capture times, against the site's ``fps``:
    the median interval of its last ``window`` frames (a dropped frame or a late one moves it
    little). A camera whose rate is off the site's by more than ``tolerance`` of it is fed
    into ticks of the wrong length: faster, its extra frames are replaced; slower, every slot
    without its frame waits ``max_wait_s`` for it."""

    def __init__(self, fps: float, window: int = 40, tolerance: float = 0.1) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps!r}")
        if window < 4:
            raise ValueError(f"window must be >= 4, got {window!r}")
        self.fps = fps
        self.window = window
        self.tolerance = tolerance
        self._last: dict[str, float] = {}
        self._gaps: dict[str, deque[float]] = {}

    def add(self, cam: str, t: float) -> None:
        """A frame of ``cam`` captured at ``t`` (one no newer than its last is ignored)."""
        last = self._last.get(cam)
        if last is not None and t <= last:
            return
        self._last[cam] = t
        if last is not None:
            self._gaps.setdefault(cam, deque(maxlen=self.window)).append(t - last)

    def rate(self, cam: str) -> float | None:
        """Frames a second, once half a window of intervals is in; else None."""
        gaps = self._gaps.get(cam)
        if gaps is None or len(gaps) < self.window // 2:
            return None
        return 1.0 / float(np.median(gaps))

    def off(self) -> dict[str, float]:
        """The cameras whose measured rate is not the site's, with their rates."""
        out = {}
        for cam in sorted(self._gaps):
            r = self.rate(cam)
            if r is not None and abs(r - self.fps) > self.tolerance * self.fps:
                out[cam] = r
        return out
