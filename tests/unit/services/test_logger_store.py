"""The logger's SQLite store and history parameters (no Zenoh needed)."""

from __future__ import annotations

from pathlib import Path

import pytest

from vtwin.common.messages import CollisionMessage
from vtwin.services.logger import CollisionLog, parse_history_parameters, selector_parameters


def _msg(t: float, ids: tuple[int, int] = (1, 2), p: float = 0.5) -> CollisionMessage:
    return CollisionMessage(t, ids, p, 4, 2, ("a", "b"), (1.0, 2.0), 1.5, "Z1")


def test_duplicates_are_dropped_by_the_natural_key(tmp_path: Path) -> None:
    log = CollisionLog(tmp_path / "c.sqlite")
    assert log.insert([("s", _msg(1.0), 0.0), ("s", _msg(1.1), 0.0)]) == 2
    # Recovery delivers the same message again: stored once.
    assert log.insert([("s", _msg(1.0), 9.0), ("s", _msg(1.2, (3, 4)), 9.0)]) == 1
    assert log.count() == 3
    rows, truncated = log.history("s", since=1.05)
    assert [r["t"] for r in rows] == [1.1, 1.2] and not truncated
    rows, _ = log.history("s", pair=(4, 3))
    assert [tuple(r["ids"]) for r in rows] == [(3, 4)]
    rows, truncated = log.history("s", limit=1)
    assert len(rows) == 1 and truncated
    assert log.history("other")[0] == []
    log.close()
    # WAL mode and the rows survive a reopen.
    again = CollisionLog(tmp_path / "c.sqlite")
    assert again.count() == 3
    assert again.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_history_parameters_are_checked() -> None:
    assert parse_history_parameters(selector_parameters("since=1.5;pair=3,4;limit=10")) == {
        "since": 1.5,
        "pair": (3, 4),
        "limit": 10,
    }
    with pytest.raises(ValueError, match="since: expected seconds"):
        parse_history_parameters({"since": "yesterday"})
    with pytest.raises(ValueError, match="pair: expected A,B"):
        parse_history_parameters({"pair": "1"})
    with pytest.raises(ValueError, match="unknown parameter"):
        parse_history_parameters({"sinse": "1"})


def test_kind_yields_and_alarm_are_stored_and_an_old_file_gets_the_columns(tmp_path: Path) -> None:
    import sqlite3

    from vtwin.services.logger import SCHEMA

    old = sqlite3.connect(str(tmp_path / "old.sqlite"))
    old.executescript(SCHEMA)  # the first schema: no kind, yields, alarm
    old.execute("INSERT INTO collision VALUES ('s','Z1',1.0,1,2,0.5,4,2,'a','b',1.0,2.0,1.5,0.0)")
    old.commit()
    old.close()
    log = CollisionLog(tmp_path / "old.sqlite")
    m = CollisionMessage(
        2.0, (1, 2), 0.9, 4, 2, ("a", "b"), (1.0, 2.0), 1.5, "Z1", "rear-end", 1, True
    )
    assert log.insert([("s", m, 0.0)]) == 1
    rows, _ = log.history("s")
    assert "kind" not in rows[0]  # the old row: nothing invented
    assert (rows[1]["kind"], rows[1]["yields"], rows[1]["alarm"]) == ("rear-end", 1, True)
