"""The history epoch: when the cloud's history began (unix us), signed into every recommendation;
a fresh or migrated history gets now, `machdr-cloud new-epoch` starts a newer one."""

from __future__ import annotations

import json
import sqlite3
import time

import pytest

from machdr.cloud.cli import main
from machdr.cloud.migrations import migrations
from machdr.cloud.store import Store
from tests.testkit import run_main


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    return run_main(main, capsys, *argv)



def test_a_fresh_history_has_an_epoch_of_now_that_stays(tmp_path):
    before = time.time_ns() // 1000
    s = Store(tmp_path / "history.db")
    e = s.epoch()
    s.close()
    assert before <= e <= time.time_ns() // 1000
    s = Store(tmp_path / "history.db")   # reopened: the same history, the same epoch
    assert s.epoch() == e
    s.close()
    other = Store(tmp_path / "other" / "history.db")   # another (e.g. wiped) data dir: newer
    assert other.epoch() > e
    other.close()


def test_a_history_migrated_to_m005_gets_an_epoch_of_now(tmp_path):
    from sqlite_utils import Database
    path = tmp_path / "history.db"
    db = Database(sqlite3.connect(str(path), isolation_level=None))
    migrations.apply(db, stop_before="m005_epoch_refusals")
    db.execute("INSERT INTO recommendations (rec_id, machine_id, created_at, status, bw_hz, "
               "payload, seq) VALUES ('r1', 'm1', 1.0, 'published', 8.0, '{}', 7)")
    db.conn.close()
    before = time.time_ns() // 1000
    s = Store(path)
    assert s.epoch() >= before
    assert [r["seq"] for r in s.recommendations("m1")] == [7]   # the sequence goes on
    assert s.refusals("m1") == []
    s.close()


def test_new_epoch_is_above_the_last_even_with_a_clock_behind(tmp_path, monkeypatch):
    s = Store(tmp_path / "history.db")
    e0 = s.epoch()
    e1 = s.new_epoch()
    assert e1 > e0 and s.epoch() == e1
    monkeypatch.setattr(time, "time_ns", lambda: 1_000_000_000)   # 1970: a clock far behind
    assert s.new_epoch() == e1 + 1
    s.close()


def test_new_epoch_command(tmp_path, capsys, monkeypatch):
    data = tmp_path / "data"
    # no history there yet: one line, exit 1, nothing created
    rc, _, err = run_cli(capsys, "new-epoch", "--data-dir", str(data))
    assert rc == 1 and "no history database at" in err and "--data-dir" in err
    assert not data.exists()
    Store(data / "history.db").close()
    old = Store(data / "history.db").epoch()
    rc, out, _ = run_cli(capsys, "new-epoch", "--data-dir", str(data), "--json")
    doc = json.loads(out)
    assert rc == 0 and doc["previous"] == old and doc["epoch"] > old
    assert doc["database"] == str(data / "history.db")
    assert Store(data / "history.db").epoch() == doc["epoch"]
    # --config: the data_dir of the cloud.toml (relative to its folder); prints the epoch
    (tmp_path / "cloud.toml").write_text('[cloud]\ndata_dir = "data"\n')
    monkeypatch.chdir(tmp_path / "data")
    rc, out, _ = run_cli(capsys, "new-epoch", "-c", str(tmp_path / "cloud.toml"))
    new = Store(data / "history.db").epoch()
    assert rc == 0 and new > doc["epoch"]
    assert out.startswith(f"history epoch {new} (") and f"was {doc['epoch']}" in out
    assert "whatever its seq" in out


@pytest.mark.parametrize("args", [["--config", "nope.toml"], ["--data-dir", "nowhere"]])
def test_new_epoch_without_a_history_is_a_one_line_error(tmp_path, capsys, monkeypatch, args):
    monkeypatch.chdir(tmp_path)
    rc, out, err = run_cli(capsys, "new-epoch", *args)
    assert rc == 1 and out == "" and len(err.strip().splitlines()) == 1
