"""``vtwin train detector --input HxW``: the sizes the detector can take, and a clear error
for the others, before any rendering starts."""

from __future__ import annotations

import argparse

import pytest

from vtwin.cli import build_parser
from vtwin.training.run import input_size


def test_input_size_takes_multiples_of_the_coarsest_stride() -> None:
    assert input_size("192x320") == (192, 320)
    assert input_size("256X416") == (256, 416)
    for bad, why in (
        ("190x320", "multiples of 32"),
        ("0x320", "multiples of 32"),
        ("320", "expected HxW"),
        ("axb", "expected HxW"),
    ):
        with pytest.raises(argparse.ArgumentTypeError, match=why):
            input_size(bad)


def test_a_bad_input_size_is_refused_on_the_command_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    parser = build_parser()
    args = parser.parse_args(["train", "detector", "--lite", "--input", "192x320"])
    assert args.input == (192, 320)
    assert parser.parse_args(["train", "detector"]).input == (256, 416)
    with pytest.raises(SystemExit) as e:
        parser.parse_args(["train", "detector", "--input", "200x320"])
    assert e.value.code == 2
    assert "multiples of 32" in capsys.readouterr().err
