"""``vtwin train detector --input WxH``: the sizes the detector can take, and a clear error
for the others, before any rendering starts."""

from __future__ import annotations

import argparse

import pytest

from vtwin.cli import build_parser
from vtwin.training.run import input_size


def test_input_size_takes_multiples_of_the_coarsest_stride() -> None:
    # Width first, as --size and --substream; the model's input is (height, width).
    assert input_size("320x192") == (192, 320)
    assert input_size("416X256") == (256, 416)
    for bad, why in (
        ("320x190", "multiples of 32"),
        ("320x0", "multiples of 32"),
        ("320", "must look like"),
        ("axb", "must look like"),
    ):
        with pytest.raises(argparse.ArgumentTypeError, match=why):
            input_size(bad)


def test_a_bad_input_size_is_refused_on_the_command_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    parser = build_parser()
    args = parser.parse_args(["train", "detector", "--lite", "--input", "320x192"])
    assert args.input == (192, 320)
    assert parser.parse_args(["train", "detector"]).input == (256, 416)
    with pytest.raises(SystemExit) as e:
        parser.parse_args(["train", "detector", "--input", "320x200"])
    assert e.value.code == 2
    assert "multiples of 32" in capsys.readouterr().err
