"""What the refactors must not change: the in-process chain's collision messages on the demo's
scenarios and the evaluation's figures on them, from truth boxes (deterministic: seeded noise).

``tests/data/pinned-demo.json`` holds them as measured; a deliberate change of the method
rewrites it with ``python -m tests.pinned SUITE_DIR`` (SUITE_DIR: the demo's suite with its
``paths.json``, as the ``bus_suite`` fixture builds it) and says so in its commit.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

PINNED = Path(__file__).parent / "data" / "pinned-demo.json"
METHODS = ("ours", "ttc", "norfair")
# Figures that measure time, not behaviour.
_TIMING = ("ms_per_frame", "stage_ms_p50", "stage_ms_p99")


def pinned_behaviour(suite: Path) -> dict[str, Any]:
    """Collision messages per scenario (every field) and ``vtwin eval`` figures per method."""
    from vtwin.common.messages import decode_tracks, encode
    from vtwin.common.paths import PathMap
    from vtwin.common.pipeline import CollisionStage, FusionStage
    from vtwin.common.site import SiteConfig
    from vtwin.harness.evaluate import EvalOptions, evaluate_suite
    from vtwin.harness.observations import ObservationSource, observations
    from vtwin.twin.truth import ScenarioTruth

    site = SiteConfig.load(suite / "site.yaml")
    path_map = PathMap.load(suite / "paths.json")
    manifest = json.loads((suite / "manifest.json").read_text())
    src = ObservationSource()
    messages: dict[str, list[dict[str, Any]]] = {}
    for info in manifest["scenarios"]:
        truth = ScenarioTruth.load(suite / info["id"] / "truth.msgpack")
        fusion = FusionStage(site, path_map)
        collision = CollisionStage.for_site(site, path_map)
        out = messages.setdefault(info["id"], [])
        for obs in observations(site, path_map, info, truth, suite / info["id"], src):
            tracks, _ = fusion.step_points(obs.t, obs.pts, obs.seen_by)
            msgs, _ = collision.step(decode_tracks(encode(tracks)))
            out.extend(asdict(m) for m in msgs)
    figures = evaluate_suite(EvalOptions(suite=suite, progress=False, methods=METHODS))
    for k in _TIMING:
        figures.pop(k)
    for brief in figures["compare"].values():
        brief.pop("ms_per_frame")
    return json.loads(json.dumps({"messages": messages, "eval": figures}))


if __name__ == "__main__":
    PINNED.write_text(json.dumps(pinned_behaviour(Path(sys.argv[1])), indent=1) + "\n")
    print(f"wrote {PINNED}")
