"""The models vtwin ships: the twin-trained vehicle detector (float, and INT8 beside it), its
lite version for edge boxes (float and INT8), and their model cards.

They are package data, found with :mod:`importlib.resources`, so a wheel install has them as
well as a checkout. Wherever a model file is asked for (``--model``, a camera's ``model:`` in
the site file) the names in :data:`NAMED` may be given instead of a path.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = [
    "DETECTOR",
    "INT8",
    "LITE",
    "LITE_INT8",
    "NAMED",
    "default_model",
    "int8_model",
    "model_path",
    "resolve_model",
]

DETECTOR = "vtwin-detector.onnx"
INT8 = "vtwin-detector-int8.onnx"  # `vtwin train quantize`: the same detector, INT8
# `vtwin train detector --lite`: a 48-channel pyramid with 1x1 laterals, a quarter cheaper.
LITE = "vtwin-detector-lite.onnx"
LITE_INT8 = "vtwin-detector-lite-int8.onnx"
NAMED = {"vtwin": DETECTOR, "vtwin-int8": INT8, "vtwin-lite": LITE, "vtwin-lite-int8": LITE_INT8}


def _packaged(name: str) -> Path:
    found = resources.files(__name__) / name
    if not isinstance(found, Path):  # a zipped install: onnxruntime needs a real file
        raise RuntimeError(f"{name} is not a file on disk ({found}); install vtwin unzipped")
    return found


def default_model() -> Path:
    """The committed detector's ONNX file (trained on twin renders; see its model card)."""
    return _packaged(DETECTOR)


def int8_model() -> Path:
    """The committed detector quantized to INT8 (see ``vtwin-detector-int8.json``)."""
    return _packaged(INT8)


def resolve_model(text: str | Path) -> Path | None:
    """A shipped model's file when ``text`` is one of :data:`NAMED`, else None."""
    name = NAMED.get(str(text))
    return _packaged(name) if name is not None else None


def model_path(text: str | Path) -> Path:
    """A model as a command line names it: one of :data:`NAMED` (its shipped file), else a path
    (an argparse ``type``)."""
    return resolve_model(text) or Path(text)
