"""``vtwin site check SITE``: validate a site file and say what each part resolves to.

Every key is checked as the services check it (:class:`vtwin.common.site.SiteConfig`); then,
per camera, its source (a file that exists and reads, or a live URL taken as given), its
calibration (a homography, or intrinsics and pose) and where the image's centre and bottom
centre land on the ground, its detect model; per zone its area; the path map (present, how
many paths and their ids, the rules of the road: from the site file's `junctions` or the path
map, how many conflicts, how many with a path that gives way) with the command that makes one
when it is missing.
Exit status 1 when something would stop ``vtwin up``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from vtwin.common.geometry import apply_homography
from vtwin.common.jsonio import dumps
from vtwin.common.site import SiteConfig

__all__ = ["add_parser", "check_site", "run"]


def _source(site: SiteConfig, cam_id: str) -> tuple[str, str | None]:
    """The camera's source as the detector resolves it, and a problem (None: fine)."""
    from vtwin.services.detector import camera_source, check_source

    try:
        src = camera_source(site, cam_id, None)
    except ValueError as exc:
        return "", str(exc)
    return src, check_source(src, site.fps)


def check_site(file: Path) -> dict[str, Any]:
    """What the site resolves to, with ``problems`` (empty when ``vtwin up`` can start)."""
    from vtwin.common.detection import Detector, DetectorError
    from vtwin.common.paths import PathMap, PathMapError
    from vtwin.services.detector import camera_model

    site = SiteConfig.load(file)
    problems: list[str] = []
    cams = []
    for cam in site.cameras:
        src, problem = _source(site, cam.id)
        if problem:
            problems.append(f"camera {cam.id}: source {src or '(none)'}: {problem}")
        h = cam.image_to_world()
        w, ht = cam.image_size
        centre, bottom = apply_homography(h, [[w / 2, ht / 2], [w / 2, ht - 1]])
        model = camera_model(site, cam.id, None)
        try:
            Detector(model)
            model_problem = None
        except DetectorError as exc:
            model_problem = str(exc)
            problems.append(f"camera {cam.id}: {exc}")
        cam_at = cam.centre()
        cams.append(
            {
                "id": cam.id,
                "source": src,
                "source_problem": problem,
                "image_size": [w, ht],
                "calibration": "intrinsics and pose" if cam.pinhole() else "homography",
                "image_centre_on_ground_m": [round(float(v), 2) for v in centre],
                "bottom_centre_on_ground_m": [round(float(v), 2) for v in bottom],
                # Where fusion takes the camera to be (its pose, or what its homography gives):
                # boxes the bottom border cuts are placed from it, or dropped where None.
                "camera_centre_m": (
                    None if cam_at is None else [round(float(v), 2) for v in cam_at]
                ),
                "model": str(model),
                "model_problem": model_problem,
            }
        )
    zones = []
    for z in site.zones:
        poly = np.asarray(z.polygon, dtype=np.float64)
        x, y = poly[:, 0], poly[:, 1]
        area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
        zones.append({"id": z.id, "vertices": len(poly), "area_m2": round(area, 1)})
    paths: dict[str, Any] = {"file": str(site.paths_file)}
    if site.paths_file.is_file():
        try:
            pm = PathMap.load(site.paths_file)
            paths.update(paths=len(pm), ids=list(pm.ids))
            rules = site.rules(pm)
            paths.update(
                rules=bool(rules),
                rules_from="site file" if site.junctions else "path map",
                conflicts=len(rules.conflicts),
                give_way=sum(c.yields is not None for c in rules.conflicts),
            )
        except (PathMapError, ValueError) as exc:
            problems.append(str(exc))
    else:
        problems.append(
            f"paths file {site.paths_file} not found: learn it from recorded traffic with "
            f"`vtwin track --site {file}` then `vtwin paths learn --tracks track-out/tracks.csv "
            f"--out {site.paths_file}`, or on a twin suite `vtwin paths build --site {file} "
            f"--out {site.paths_file}`"
        )
    if not site.cameras:
        problems.append("the site has no cameras")
    return {
        "site": site.site,
        "file": str(file),
        "fps": site.fps,
        "cameras": cams,
        "zones": zones,
        "paths": paths,
        "ground": None if site.ground is None else site.ground.__dict__,
        "alarm_p": site.thresholds.alarm_p,
        "problems": problems,
    }


def _print(report: dict[str, Any]) -> None:
    print(f"site {report['site']} ({report['file']}), cameras at {report['fps']:g} fps")
    for c in report["cameras"]:
        print(
            f"  camera {c['id']}: {c['source'] or '(no source)'}"
            + (f"  <- {c['source_problem']}" if c["source_problem"] else "")
        )
        print(
            f"    {c['image_size'][0]}x{c['image_size'][1]}, {c['calibration']}; image centre "
            f"on the ground at {c['image_centre_on_ground_m']} m, bottom centre at "
            f"{c['bottom_centre_on_ground_m']} m"
        )
        at = c["camera_centre_m"]
        print(
            "    camera position unknown (a view straight down?): boxes cut by the image's "
            "bottom border are dropped"
            if at is None
            else f"    camera at {at[:2]} m, {at[2]:g} m up"
            + (" (from its homography)" if c["calibration"] == "homography" else "")
        )
        print(
            f"    model {c['model']}" + (f"  <- {c['model_problem']}" if c["model_problem"] else "")
        )
    for z in report["zones"]:
        print(f"  zone {z['id']}: {z['vertices']} vertices, {z['area_m2']} m2")
    if not report["zones"]:
        print("  no zones: collision messages go to zone 'site'")
    p = report["paths"]
    if "paths" in p:
        print(f"  paths {p['file']}: {p['paths']} paths ({', '.join(p['ids'])})")
        # No "rules": the site's rules of the road did not resolve (the problem says why).
        if p.get("rules"):
            print(
                f"    rules of the road from the {p['rules_from']}: {p['conflicts']} conflicts, "
                f"{p['give_way']} with a path that gives way"
            )
        elif "rules" in p:
            print("    no rules of the road: every conflict is judged by the forecast alone")
    if report["ground"]:
        g = report["ground"]
        print(f"  ground frame {g['kind']} {g['zone']} origin {g['origin']}")
    for line in report["problems"]:
        print(f"problem: {line}", file=sys.stderr)
    if not report["problems"]:
        print("ok: vtwin up can start on this site")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "check", help="validate a site file and say what each camera and zone resolves to"
    )
    p.add_argument("site", type=Path, help="site file")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    report = check_site(args.site)
    if args.json:
        print(dumps(report))
    else:
        _print(report)
    return 1 if report["problems"] else 0
