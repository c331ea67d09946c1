"""A plain wheel install works: one import name, the committed model inside it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_wheel_installs_one_package_with_its_model(tmp_path: Path) -> None:
    """Regression: the model was found relative to the sources, which only an editable install
    has, and the wheel installed five generic top-level names (common, services, ...)."""
    try:
        subprocess.run(
            [
                sys.executable,
                "-m",
                "pip",
                "wheel",
                "--no-deps",
                "-q",
                "-w",
                str(tmp_path),
                str(ROOT),
            ],
            check=True,
            capture_output=True,
        )
    finally:  # setuptools builds in the source tree
        shutil.rmtree(ROOT / "build" / "lib", ignore_errors=True)
        for d in (ROOT / "build").glob("bdist.*"):
            shutil.rmtree(d, ignore_errors=True)
    (wheel,) = tmp_path.glob("vtwin-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"vtwin"}, top
    assert "vtwin/models/vtwin-detector.onnx" in names

    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), wheel],
        check=True,
        capture_output=True,
    )
    code = (
        "import vtwin.models, vtwin.cli; from vtwin.models import default_model; "
        "m = default_model(); print(vtwin.models.__file__); print(m, m.stat().st_size)"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert res.returncode == 0, res.stderr
    module_file, model_line = res.stdout.splitlines()
    assert module_file.startswith(str(site)), module_file
    assert model_line.startswith(str(site)) and int(model_line.split()[1]) > 1_000_000
    res = subprocess.run(
        [sys.executable, "-m", "vtwin.cli", "--help"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0 and "collision" in res.stdout, res.stderr
