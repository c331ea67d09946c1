"""The models vtwin ships: the twin-trained vehicle detector and its model card.

They are package data, found with :mod:`importlib.resources`, so a wheel install has them as
well as a checkout.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["DETECTOR", "default_model"]

DETECTOR = "vtwin-detector.onnx"


def default_model() -> Path:
    """The committed detector's ONNX file (trained on twin renders; see its model card)."""
    found = resources.files(__name__) / DETECTOR
    if not isinstance(found, Path):  # a zipped install: onnxruntime needs a real file
        raise RuntimeError(f"{DETECTOR} is not a file on disk ({found}); install vtwin unzipped")
    return found
