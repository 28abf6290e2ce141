"""The agent's audit log is durable, ordered and cannot be rewritten."""

import sqlite3
from typing import get_args

import pytest

from machdr.agent.audit import AuditError, AuditLog
from machdr.shared.recommendation import Action, AuditReport


def test_entries_survive_reopen_in_order_and_queue_for_publishing(tmp_path):
    log = AuditLog(tmp_path / "audit.db", "m1")
    a = log.append("applied", axis="X", rec_id="r1", before={"kpp": 1.0}, after={"kpp": 2.0},
                   reason="auto policy")
    b = log.append("refused", axis="Y", rec_id="r2", reason="kpp above bound")
    log.close()
    log = AuditLog(tmp_path / "audit.db", "m1")
    got = log.entries()
    assert [e.change_id for e in got] == [a.change_id, b.change_id]
    assert got[0].before == {"kpp": 1.0} and got[0].after == {"kpp": 2.0}
    assert {e.change_id for e in log.unpublished()} == {a.change_id, b.change_id}
    log.mark_published(a.change_id)
    assert [e.change_id for e in log.unpublished()] == [b.change_id]
    assert [e.action for e in log.entries(axis="Y")] == ["refused"]


def test_log_is_append_only(tmp_path):
    log = AuditLog(tmp_path / "audit.db", "m1")
    log.append("applied", axis="X", reason="x")
    for sql in ("UPDATE entries SET reason = 'forged'", "DELETE FROM entries"):
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            log.db.execute(sql)
    assert log.entries()[0].reason == "x"


def test_unknown_action_and_unusable_path(tmp_path):
    log = AuditLog(tmp_path / "audit.db", "m1")
    with pytest.raises(ValueError):
        log.append("deleted")
    with pytest.raises(ValueError):   # never written, so no longer an action
        log.append("restored")
    (tmp_path / "f").write_text("")
    with pytest.raises(AuditError, match="cannot open audit log"):
        AuditLog(tmp_path / "f" / "audit.db", "m1")


def test_every_action_is_one_an_audit_report_carries(tmp_path):
    """The log takes exactly the actions of the one Action type, and each reaches the cloud."""
    log = AuditLog(tmp_path / "audit.db", "m1")
    for action in get_args(Action):
        e = log.append(action, axis="X")
        AuditReport(change_id=e.change_id, machine_id="m1", at=e.at, axis=e.axis, action=e.action)
    assert [e.action for e in log.entries()] == list(get_args(Action))
