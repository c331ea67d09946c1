"""README stays true where it spells out the code: the site-file key table, the collision
message's fields, and the subscriber example (it compiles)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from vtwin.common.messages import CollisionMessage
from vtwin.common.site import (
    CameraConfig,
    CameraPose,
    GiveWayConfig,
    GroundConfig,
    Intrinsics,
    JunctionConfig,
    SiteConfig,
    StopLineConfig,
    Thresholds,
    ZoneConfig,
)

README = (Path(__file__).parents[2] / "README.md").read_text()


def test_every_site_key_is_in_the_reference_table() -> None:
    tables = [
        (SiteConfig, ""),
        (GroundConfig, "ground."),
        (CameraConfig, "cameras[]."),
        (Intrinsics, "cameras[].intrinsics."),
        (CameraPose, "cameras[].pose."),
        (ZoneConfig, "zones[]."),
        (JunctionConfig, "junctions[]."),
        (GiveWayConfig, "junctions[].give_way[]."),
        (StopLineConfig, "junctions[].stop_lines[]."),
        (Thresholds, "thresholds."),
    ]
    for cls, prefix in tables:
        for f in dataclasses.fields(cls):
            if f.metadata.get("internal"):
                continue
            assert f"| `{prefix}{f.name}` |" in README, f"{prefix}{f.name} missing from README"


def test_every_collision_field_is_documented() -> None:
    msg = CollisionMessage(1.0, (1, 2), 0.5, 4, 2, ("a", "b"), (0.0, 0.0), 1.0, "z", "crossing",
                           1, True)  # fmt: skip
    section = README.split("## Subscribing from your own code")[1].split("\n## ")[0]
    for key in msg.to_wire():
        assert f"`{key}`" in section, f"collision field {key} missing from README"


def test_the_subscriber_example_compiles() -> None:
    section = README.split("## Subscribing from your own code")[1].split("\n## ")[0]
    (code,) = re.findall(r"```python\n(.*?)```", section, re.S)
    compile(code, "README subscriber example", "exec")
