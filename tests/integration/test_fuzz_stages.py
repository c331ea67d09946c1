"""The tracker's and the collision service's work on anything the decoders let through, with
a real site and path map: never an exception, and what they publish decodes again."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vtwin.common.messages import MessageError, decode_detections, decode_tracks, encode

pytestmark = pytest.mark.integration

coord = st.one_of(
    st.floats(-1e6, 1e6, allow_nan=False),
    st.sampled_from([0.0, -1.0, 1279.0, 1280.0, 719.0, 720.0, 1e300, -1e300, 5e-324]),
)


@st.composite
def detections_payload(draw: Any) -> bytes:
    n = draw(st.integers(0, 40))
    rows = []
    for _ in range(n):
        x1, y1 = draw(coord), draw(coord)
        rows.append(
            [x1, y1, x1 + draw(st.floats(0, 2000)), y1 + draw(st.floats(0, 2000)),
             draw(st.floats(-5, 5)), draw(st.sampled_from([0, 2, 7, 79, -1, 1e9]))]
        )  # fmt: skip
    doc = {
        "v": 1,
        "cam": draw(st.sampled_from(["cam1", "cam2", "cam3", "cam4", "cam9"])),
        "seq": draw(st.integers(0, 2**63 - 1)),
        "t": draw(st.sampled_from([1.7e9, 0.0, 1e15])) + draw(st.floats(0, 100)),
        "size": [draw(st.sampled_from([1280, 640, 1, 65536])), draw(st.sampled_from([720, 1]))],
        "boxes": rows,
    }
    return bytes(msgpack.packb(doc))


@pytest.fixture(scope="module")
def fusion(bus_suite: Path) -> Any:
    from vtwin.common.paths import PathMap
    from vtwin.common.pipeline import FusionStage
    from vtwin.common.site import SiteConfig

    site = SiteConfig.load(bus_suite / "site.yaml")
    return lambda: FusionStage(site, PathMap.load(site.paths_file))


@settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.lists(st.lists(detections_payload(), min_size=1, max_size=4), min_size=1, max_size=5))
def test_the_fusion_stage_never_fails_on_decoded_detections(fusion: Any, ticks: Any) -> None:
    from vtwin.common.collision import CollisionConfig
    from vtwin.common.pipeline import CollisionStage

    stage = fusion()
    collide = CollisionStage(CollisionConfig(), lambda xy: "z1")
    t = 1.7e9
    for k, payloads in enumerate(ticks):
        frames = {}
        for p in payloads:
            try:
                m = decode_detections(p)
            except MessageError:
                continue
            frames[m.cam] = m
        tracks, _ = stage.step(t + 0.05 * k, frames)
        decoded = decode_tracks(encode(tracks))  # finite, well-formed
        out, _ = collide.step(decoded)
        assert all(0.0 <= m.p <= 1.0 for m in out)
        assert np.isfinite([tr.xy for tr in decoded.tracks]).all() if decoded.tracks else True
