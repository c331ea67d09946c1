"""The tracker's turn counts kept across restarts: read back as written, a file that is not one
stops the start without being overwritten, paths the map lacks are kept, a failed write is
retried."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vtwin.services.tracker import TurnCountsFile


def test_counts_come_back_as_written_and_unknown_paths_are_kept(tmp_path: Path) -> None:
    file = tmp_path / "turns.json"
    first = TurnCountsFile(file, "main")
    assert first.load() == {} and first.state == "not saved yet"
    first.unknown = {"old-path": 4.0}
    first.save({"p1": 3.0, "p2": 1.0})
    assert first.state == "saved"
    again = TurnCountsFile(file, "main")
    assert again.load() == {"p1": 3.0, "p2": 1.0, "old-path": 4.0}
    assert not list(tmp_path.glob("*.tmp"))  # written whole, then renamed into place


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{not json", "not a turn counts file"),
        ('{"format": "vtwin-paths"}', "not a turn counts file (format vtwin-turn-counts)"),
        ('{"format": "vtwin-turn-counts", "site": "other", "counts": {}}',
         "turn counts of site 'other', not 'main'"),
        ('{"format": "vtwin-turn-counts", "site": "main", "counts": {"p1": -1}}',
         "counts must map path ids to numbers >= 0"),
        ('{"format": "vtwin-turn-counts", "site": "main", "counts": [1]}',
         "counts must map path ids to numbers >= 0"),
    ],
)  # fmt: skip
def test_a_file_that_is_not_one_is_named_and_left_alone(
    tmp_path: Path, text: str, message: str
) -> None:
    file = tmp_path / "turns.json"
    file.write_text(text)
    with pytest.raises(ValueError, match="turns.json: ") as exc:
        TurnCountsFile(file, "main").load()
    assert message in str(exc.value)
    assert file.read_text() == text


def test_a_write_that_fails_is_reported_and_tried_again(tmp_path: Path) -> None:
    file = tmp_path / "gone" / "turns.json"
    turns = TurnCountsFile(file, "main")
    turns.save({"p1": 1.0})
    assert turns.state.startswith("not saved:") and not file.exists()
    file.parent.mkdir()
    turns.save({"p1": 1.0})
    assert turns.state == "saved"
    assert json.loads(file.read_text())["counts"] == {"p1": 1.0}
