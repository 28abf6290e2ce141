"""`machdr-cloud run --role ...`: each role builds only its parts; [store] and [monitor] shard
settings are checked once, with one-line errors."""

from __future__ import annotations

import pytest

from machdr.cloud import config
from machdr.cloud.service import build
from machdr.shared.errors import ConfigError

CLIENT = {"listen": [], "connect": ["tcp/127.0.0.1:9"]}


def _names(role: str, tmp_path, **doc) -> list[str]:
    cfg = config.parse({"cloud": {"data_dir": str(tmp_path)}, "zenoh": CLIENT, **doc})
    daemon, parts = build(cfg, role)
    try:
        return [c.name for c in daemon.components]
    finally:
        if "store" in parts:
            parts["store"].close()


def test_each_role_runs_only_its_parts(tmp_path):
    assert _names("all", tmp_path) == ["history", "zenoh", "pipeline", "agents", "queries", "ingest",
                                       "dashboard"]
    assert _names("ingest", tmp_path) == ["history", "zenoh", "pipeline", "agents", "ingest"]
    assert _names("monitor", tmp_path) == ["history", "zenoh", "agents", "queries", "dashboard"]
    assert _names("worker", tmp_path) == ["history", "zenoh", "pipeline"]
    cfg = config.parse({"zenoh": {"listen": ["tcp/127.0.0.1:9"]}})
    daemon, parts = build(cfg, "router")
    assert [c.name for c in daemon.components] == ["zenoh"] and "store" not in parts


def test_the_role_parts_take_only_their_subscriptions(tmp_path):
    cfg = config.parse({"cloud": {"data_dir": str(tmp_path)}, "zenoh": CLIENT})
    for role, audits, agents, runs in (("ingest", True, False, False), ("monitor", False, True, False),
                                       ("worker", False, False, True), ("all", True, True, True)):
        _, parts = build(cfg, role)
        w = parts["agents"]
        assert (w.audits, w.agents, parts["pipeline"].runs_jobs) == (audits, agents, runs), role
        assert parts["pipeline"].me.endswith(f":{role}")
        parts["store"].close()


def test_a_router_role_needs_something_to_listen_on(tmp_path):
    with pytest.raises(ConfigError, match="--role router needs a router to host"):
        build(config.parse({"zenoh": CLIENT}), "router")


def test_monitor_shards_split_the_fleet_and_cover_it_once():
    ids = [f"m{i:04d}" for i in range(400)]
    shards = [config.MonitorSection(shard=f"{i}/3") for i in range(3)]
    owners = [[s.owns(m) for s in shards] for m in ids]
    assert all(sum(o) == 1 for o in owners)                    # every machine in one shard
    assert min(sum(o[i] for o in owners) for i in range(3)) > 100   # spread, not lumped
    listed = config.MonitorSection(machines=["m1", "m2"])
    assert listed.owns("m1") and not listed.owns("m3")
    assert config.MonitorSection().owns("anything")


@pytest.mark.parametrize("doc, msg", [
    ({"monitor": {"shard": "2/2"}}, "shard '2/2' must be"),
    ({"monitor": {"shard": "half"}}, "shard 'half' must be"),
    ({"monitor": {"shard": "0/2", "machines": ["m1"]}}, "machines or shard, not both"),
    ({"store": {"url": "mysql://x"}}, "must start with postgresql://"),
    ({"store": {"lease_s": 0}}, "greater than 0"),
    ({"cloud": {"role": "boss"}}, "role"),
    ({"store": {"lease": 3}}, "lease"),
])
def test_bad_store_and_shard_settings_are_one_line_errors(doc, msg):
    with pytest.raises(ConfigError, match=msg) as e:
        config.parse(doc)
    assert "\n" not in str(e.value)


def test_the_cli_takes_role_and_store_url(capsys):
    from machdr.cloud.cli import main
    with pytest.raises(SystemExit) as e:
        main(["run", "--role", "boss"])
    assert e.value.code == 2
    assert "boss" in capsys.readouterr().err
