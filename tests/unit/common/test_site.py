from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml

from vtwin.common.geometry import apply_homography
from vtwin.common.paths import PathMap, RoutePath
from vtwin.common.site import SiteConfig, SiteConfigError

EXAMPLE = Path(__file__).parents[3] / "deploy" / "example-site" / "site.yaml"


def test_example_site_loads_with_defaults_filled_in() -> None:
    site = SiteConfig.load(EXAMPLE)
    assert [c.id for c in site.cameras] == ["cam1", "cam2"]
    assert site.thresholds.d == 1.5
    assert site.thresholds.min_hits == 3  # default
    assert site.paths_file == EXAMPLE.parent / "paths.json"
    assert site.zone_of([0.0, 0.0]) == "junction"
    assert site.zone_of([50.0, 0.0]) == "site"


def test_camera_model_gives_a_ground_homography() -> None:
    """A pixel from the model's own projection maps back to the same ground point."""
    cam = SiteConfig.load(EXAMPLE).camera("cam1")
    model = cam.pinhole()
    assert model is not None
    world = np.array([[0.0, 0.0], [3.0, -2.0]])
    px = apply_homography(model.world_to_image(), world)
    np.testing.assert_allclose(apply_homography(cam.image_to_world(), px), world, atol=1e-6)


def test_site_round_trips_through_yaml(tmp_path: Path) -> None:
    site = SiteConfig.load(EXAMPLE)
    site.save(tmp_path / "site.yaml")
    again = SiteConfig.load(tmp_path / "site.yaml")
    assert again == site


def _doc() -> dict:
    return yaml.safe_load(EXAMPLE.read_text())


def _bad(doc: dict, tmp_path: Path) -> str:
    file = tmp_path / "bad.yaml"
    file.write_text(yaml.safe_dump(doc))
    with pytest.raises(SiteConfigError) as err:
        SiteConfig.load(file)
    assert str(file) in str(err.value)
    return str(err.value)


@pytest.mark.parametrize(
    ("edit", "key", "problem"),
    [
        (lambda d: d.update(sites="x"), "sites", "unknown key"),
        (lambda d: d["thresholds"].update(dtt=1), "thresholds.dtt", "unknown key"),
        (lambda d: d["cameras"][1]["pose"].update(pitch=3), "cameras[1].pose.pitch", "unknown key"),
        (lambda d: d["thresholds"].update(d=-1), "thresholds.d", "must be > 0"),
        (lambda d: d["thresholds"].update(alarm_p=1.5), "thresholds.alarm_p", "must be <= 1"),
        (lambda d: d["thresholds"].update(n_future=2.5), "thresholds.n_future", "integer"),
        (lambda d: d["thresholds"].update(dt="fast"), "thresholds.dt", "number"),
        (lambda d: d.update(fps=0), "fps", "must be >= 1"),
        (lambda d: d.update(fps="fast"), "fps", "number"),
        (lambda d: d["thresholds"].update(history_k=1.5), "thresholds.history_k", "integer"),
        (lambda d: d["thresholds"].update(alarm_hold=0), "thresholds.alarm_hold", ">= 1"),
        (
            lambda d: d["thresholds"].update(accel_ticks=20, accel_s=1.0),
            "thresholds.accel_ticks",
            "not both",
        ),
        (lambda d: d.update(fps=-5, thresholds={"history_k": 2}), "fps", "must be >= 1"),
        (
            lambda d: d["cameras"][0].update(homography=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
            "cameras[0].homography",
            "disagrees with the camera's intrinsics and pose",
        ),
        (lambda d: d["cameras"][0].pop("pose"), "cameras[0]", "go together"),
        (
            lambda d: [d["cameras"][0].pop(k) for k in ("pose", "intrinsics")],
            "cameras[0]",
            "either 'homography' or both",
        ),
        (lambda d: d["cameras"][1].update(id="cam1"), "cameras[1].id", "duplicate"),
        (lambda d: d["zones"][0].update(polygon=[[0, 0], [1, 1]]), "zones[0].polygon", ">= 3"),
        (lambda d: d.update(site="a/b"), "site", "key-safe"),
        (lambda d: d.update(cameras={}), "cameras", "must be a list"),
        (
            lambda d: d.update(junctions=[{"stop_lines": [{"path": "p1", "at": [0, 1], "s": 3}]}]),
            "junctions[0].stop_lines[0]",
            "either 'at'",
        ),
        (
            lambda d: d.update(junctions=[{"stop_lines": [{"path": "p1", "s": 3, "tls": "T"}]}]),
            "junctions[0].stop_lines[0]",
            "'tls' and 'link' go together",
        ),
        (
            lambda d: d.update(junctions=[{"give_way": [{"path": "p1"}]}]),
            "junctions[0].give_way[0]",
            "needs 'path' and 'to'",
        ),
        (lambda d: d.update(junctions=[{"id": "J"}, {"id": "J"}]), "junctions[1].id", "unique"),
    ],
)
def test_bad_site_file_names_the_file_and_key(tmp_path: Path, edit, key: str, problem: str) -> None:
    doc = _doc()
    edit(doc)
    msg = _bad(doc, tmp_path)
    assert f": {key}:" in msg
    assert problem in msg


def test_singular_homography_is_rejected(tmp_path: Path) -> None:
    doc = _doc()
    doc["cameras"][0] = {"id": "cam1", "homography": [[1, 0, 0], [2, 0, 0], [0, 0, 1]]}
    assert "singular" in _bad(doc, tmp_path)


def test_unreadable_and_invalid_yaml_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(SiteConfigError, match="cannot read site file"):
        SiteConfig.load(tmp_path / "missing.yaml")
    file = tmp_path / "broken.yaml"
    file.write_text("site: [unclosed")
    with pytest.raises(SiteConfigError, match="not valid YAML"):
        SiteConfig.load(file)


def test_thresholds_configure_every_stage() -> None:
    thr = SiteConfig.load(EXAMPLE).thresholds
    assert thr.prediction(20.0).d_path == thr.d_path
    assert thr.collision().dt == thr.dt
    assert thr.tracker().min_hits == thr.min_hits
    fusion = dataclasses.replace(thr, ground_along_m=2.0, ground_across_m=0.6).fusion()
    assert (fusion.along_m, fusion.across_m) == (2.0, 0.6)
    assert (fusion.depth_m, fusion.min_box_px) == (thr.ground_depth_m, thr.min_box_px)


@pytest.mark.parametrize("fps", [10.0, 20.0, 25.0, 30.0])
def test_thresholds_mean_the_same_seconds_at_any_frame_rate(fps: float) -> None:
    """The stages count ticks; at each rate they are the site file's seconds (at 20 fps, the
    stages' own defaults: a site that sets nothing runs as the bare stages do)."""
    from vtwin.common.prediction import PredictionConfig

    thr = SiteConfig().thresholds
    pred, alarm = thr.prediction(fps), thr.alarm(fps)
    assert pred.history_k / fps == pytest.approx(thr.history_step_s, abs=0.5 / fps + 1e-9)
    assert pred.accel_ticks / fps == pytest.approx(thr.accel_s, abs=0.5 / fps + 1e-9)
    assert alarm.hold == 1
    held = SiteConfig.from_dict({"thresholds": {"alarm_hold_s": 0.2}}).thresholds.alarm(fps)
    assert (held.hold - 1) / fps == pytest.approx(0.2, abs=0.5 / fps + 1e-9)
    if fps == 20.0:
        assert pred == PredictionConfig()


def test_a_short_acceleration_window_is_the_history_window_at_least() -> None:
    thr = SiteConfig.from_dict({"thresholds": {"accel_s": 0.05}}).thresholds
    pred = thr.prediction(20.0)
    assert pred.accel_ticks == pred.span == 9
    none = SiteConfig.from_dict({"thresholds": {"accel_s": 0}}).thresholds
    assert none.prediction(20.0).accel_ticks == 0


@pytest.mark.parametrize("fps", [10, 20, 25])
def test_an_older_site_files_ticks_are_read_as_the_seconds_they_meant(fps: int) -> None:
    """``history_k``, ``accel_ticks`` and ``alarm_hold`` were ticks at the file's rate: read,
    they give the stages exactly those ticks, and the file written again says seconds."""
    old = {"fps": fps, "thresholds": {"history_k": 3, "accel_ticks": 24, "alarm_hold": 2}}
    site = SiteConfig.from_dict(old)
    assert site.thresholds.prediction(fps).history_k == 3
    assert site.thresholds.prediction(fps).accel_ticks == 24
    assert site.thresholds.alarm(fps).hold == 2
    written = site.to_dict()["thresholds"]
    assert not {"history_k", "accel_ticks", "alarm_hold"} & set(written)
    assert written["history_step_s"] == pytest.approx(3 / fps)
    assert SiteConfig.from_dict(site.to_dict()) == site


def test_a_camera_names_its_own_detect_model(tmp_path: Path) -> None:
    from vtwin.models import default_model
    from vtwin.services.detector import camera_model

    h = [[0.05, 0.0, 0.0], [0.0, -0.05, 12.0], [0.0, 0.0, 1.0]]
    doc = {
        "site": "s",
        "cameras": [
            {"id": "a", "homography": h, "model": "models/coco.onnx"},
            {"id": "b", "homography": h},
        ],
    }
    f = tmp_path / "site.yaml"
    f.write_text(yaml.safe_dump(doc))
    site = SiteConfig.load(f)
    assert camera_model(site, "a", None) == tmp_path / "models" / "coco.onnx"
    assert camera_model(site, "b", None) == default_model()
    assert camera_model(site, "a", Path("/x.onnx")) == Path("/x.onnx")  # --model wins
    assert "model" not in site.to_dict()["cameras"][1]  # unset stays out of the file


def _crossroads(tmp_path: Path, junctions: list[dict]) -> SiteConfig:
    PathMap(
        [
            RoutePath("north", np.array([[0.0, -30.0], [0.0, 30.0]])),
            RoutePath("east", np.array([[-30.0, 0.0], [30.0, 0.0]])),
        ]
    ).save(tmp_path / "paths.json")
    doc = _doc()
    doc["junctions"] = junctions
    (tmp_path / "site.yaml").write_text(yaml.safe_dump(doc))
    return SiteConfig.load(tmp_path / "site.yaml")


def test_rules_written_in_the_site_file_replace_the_path_maps(tmp_path: Path) -> None:
    site = _crossroads(
        tmp_path,
        [{"id": "J", "give_way": [{"path": "north", "to": ["east"]}],
          "stop_lines": [{"path": "north", "at": [0.0, -6.0], "tls": "T1", "link": 0}]}],
    )  # fmt: skip
    rules = site.rules(PathMap.load(site.paths_file))
    (c,) = rules.conflicts
    assert {c.a, c.b} == {"north", "east"} and c.node == "J"
    assert (c.a if c.yields == "a" else c.b) == "north"
    link = rules.link("north", "J")
    assert link is not None and link.tls == "T1" and abs(link.stop_s - 24.0) < 0.3
    # Without junctions in the site file the path map's rules (here none) stand.
    bare = SiteConfig.load(EXAMPLE)
    assert bare.rules(PathMap.load(site.paths_file)) == PathMap.load(site.paths_file).rules


def test_site_rules_naming_a_path_the_map_lacks_name_the_site_file(tmp_path: Path) -> None:
    site = _crossroads(tmp_path, [{"give_way": [{"path": "south", "to": ["east"]}]}])
    with pytest.raises(SiteConfigError) as err:
        site.rules(PathMap.load(site.paths_file))
    assert str(tmp_path / "site.yaml") in str(err.value)
    assert "names path 'south', which the path map does not have (it has east, north)" in str(
        err.value
    )


def test_site_check_reports_rules_that_do_not_resolve_as_a_problem(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Regression: `vtwin site check` on a site whose junctions name a path the map lacks
    failed with a KeyError while printing; it prints the site and the problem, exit 1."""
    import argparse

    from vtwin.survey.sitecheck import run

    _crossroads(tmp_path, [{"give_way": [{"path": "south", "to": ["east"]}]}])
    assert run(argparse.Namespace(site=tmp_path / "site.yaml", json=False)) == 1
    out, err = capsys.readouterr()
    assert "paths" in out and "rules of the road" not in out
    assert "problem:" in err and "names path 'south'" in err
