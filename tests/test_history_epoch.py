"""A cloud that loses its history, or is restored from an older backup, is followed again by its
agents: the real cloud and agent daemons on an in-process router, recommendations signed with the
store's history epoch, the agent requiring signatures (manual policy: accepted = pending)."""

from __future__ import annotations

import logging
import shutil
import sqlite3
from pathlib import Path

import pytest

from machdr.shared import signing
from machdr.shared.recommendation import Recommendation

from tests.testkit import (agent_doc, audit_entries, cli, cloud_doc, kpp_recommendation, running, toml_text,
                           wait_for)

pytestmark = pytest.mark.slow


def rec(rec_id: str, factor: float = 1.1) -> Recommendation:
    return kpp_recommendation(rec_id, 0, factor)



class Cloud:
    """The cloud daemon on one data dir, publishing as its pipeline does: store, then sign."""

    def __init__(self, root: Path, endpoint: str):
        from machdr.cloud import config as cloud_config
        doc = cloud_doc(endpoint)
        doc["signing"] = {"private_key": "signing.key", "ttl_s": 600.0}
        doc["tuning"] = {"auto_tune": False}
        (root / "cloud.toml").write_text(toml_text(doc))
        self.cfg = cloud_config.load(root / "cloud.toml")
        self.db = root / "cloud-data" / "history.db"

    def __enter__(self):
        from machdr.cloud import service
        self.daemon, self.parts = service.build(self.cfg)
        self._run = running(self.daemon)
        self._run.__enter__()
        wait_for(lambda: self.parts["zenoh"].connected, 20, "the cloud on the router")
        return self

    def __exit__(self, *exc):
        self._run.__exit__(*exc)

    def publish(self, rec_id: str) -> int:
        store, r = self.parts["store"], rec(rec_id)
        seq = store.add_recommendation(rec_id, "mcu5x", None, r.model_dump(mode="json"))
        self.parts["pipeline"].publish(r.model_copy(update={"seq": seq}))
        return seq


def test_wiped_and_restored_histories_are_followed_again(zenoh_router, tmp_path, caplog):
    from machdr.agent import config as agent_config
    from machdr.agent import daemon as agent_daemon
    key = signing.generate_key()
    signing.save_private_key(key, tmp_path / "signing.key")
    signing.save_public_key(key, tmp_path / "cloud.pub")
    doc = agent_doc(zenoh_router, policy="manual", verify=False)
    doc["security"] = {"public_keys": ["cloud.pub"], "require_signature": True}
    (tmp_path / "agent.toml").write_text(toml_text(doc))
    agent_d, agent = agent_daemon.build(agent_config.load(tmp_path / "agent.toml"))
    state = tmp_path / "state"

    def entries(action):
        return [e for e in audit_entries(state) if e.action == action]

    def pending(rec_id):
        wait_for(lambda: any(e.rec_id == rec_id for e in entries("pending")), 20, f"{rec_id} pending")

    caplog.set_level(logging.INFO, "machdr.signing")
    with running(agent_d):
        wait_for(lambda: agent.z.connected, 20, "the agent on the router")
        cloud = Cloud(tmp_path, zenoh_router)
        with cloud:
            e1 = cloud.parts["store"].epoch()
            assert cloud.publish("a1") == 1
            pending("a1")
            with sqlite3.connect(cloud.db) as src, sqlite3.connect(tmp_path / "backup.db") as dst:
                src.backup(dst)                    # the nightly backup: seq 1 of epoch e1
            assert cloud.publish("a2") == 2 and cloud.publish("a3") == 3
            pending("a3")
        # The data directory is lost: a new history, seq 1 again, in a newer epoch: accepted.
        shutil.rmtree(cloud.db.parent)
        caplog.clear()
        with cloud:
            e2 = cloud.parts["store"].epoch()
            assert e2 > e1 and cloud.publish("b1") == 1
            pending("b1")
        assert [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING] == [
            f"new history epoch {e2} for machine mcu5x (was {e1}): the cloud's history was "
            "re-created; sequence restarts at seq 1"]
        # The old backup is restored: its epoch is older than the one the agent follows now.
        shutil.rmtree(cloud.db.parent)
        cloud.db.parent.mkdir()
        shutil.copy(tmp_path / "backup.db", cloud.db)
        with cloud:
            assert cloud.parts["store"].epoch() == e1 and cloud.publish("c2") == 2
            wait_for(lambda: any("stale_epoch" in e.reason for e in entries("refused")), 20,
                     "the restored history's recommendation refused")
            why = next(e.reason for e in entries("refused") if "stale_epoch" in e.reason)
            assert "machdr-cloud new-epoch --config /etc/machdr/cloud.toml" in why
            # the documented recovery, on the running cloud
            out = cli("machdr-cloud", "new-epoch", "--config", str(tmp_path / "cloud.toml")).stdout
            e3 = cloud.parts["store"].epoch()
            assert e3 > e2 and f"history epoch {e3}" in out
            assert cloud.publish("c3") == 3
            pending("c3")
    assert [e.rec_id for e in entries("pending")] == ["a1", "a2", "a3", "b1", "c3"]
    assert len(entries("refused")) == 1
