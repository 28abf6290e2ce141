"""The daemon path of a capture plan through real Zenoh (127.0.0.1): the agent daemon captures
three repeats of X at one position (`machdr-agent capture --repeat 3`, which sends a running
agent one control request per capture, naming its place in the plan), uploads each (spool → Zenoh →
ingest), and the cloud daemon's recommendation carries the spread with n = 3 and the coherence;
a single capture before them is recommended without spread (docs/daemons.md, "Repeats and the
run-to-run spread")."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from machdr.shared.errors import ConfigError

from tests.testkit import agent_doc, cloud_doc, run_main, running, toml_text, wait_for

MACHINES = Path(__file__).resolve().parents[2] / "shared" / "machines"


def _configs(root: Path, endpoint: str):
    from machdr.agent import config as agent_config
    from machdr.cloud import config as cloud_config
    solo = root / "mcu5x-solo.toml"   # every axis its own sync group: X alone is tuned
    solo.write_text(re.sub(r"(?m)^sync_groups = .*$", "sync_groups = []",
                           (MACHINES / "mcu5x.toml").read_text()))
    # manual policy: the recommendations wait (nothing is applied between the plan's captures)
    (root / "agent.toml").write_text(toml_text(agent_doc(endpoint, duration_s=1.0, policy="manual")))
    doc = cloud_doc(endpoint, summary_s=0.5)
    doc["machines"] = {"mcu5x": {"file": str(solo)}}
    (root / "cloud.toml").write_text(toml_text(doc))
    return agent_config.load(root / "agent.toml"), cloud_config.load(root / "cloud.toml")


def test_a_plans_repeats_through_the_daemons_give_the_spread(zenoh_router, tmp_path, capsys):
    from machdr.agent import daemon as agent_daemon
    from machdr.agent.cli import main
    from machdr.cloud import service
    acfg, ccfg = _configs(tmp_path, zenoh_router)
    cloud, parts = service.build(ccfg)
    agent_d, agent = agent_daemon.build(acfg)
    control = agent_d.components[[type(c).__name__ for c in agent_d.components].index("ControlServer")]
    store = parts["store"]
    conf = str(tmp_path / "agent.toml")
    with running(cloud), running(agent_d) as alt:
        wait_for(lambda: parts["ingest"].ingest is not None and agent.z.connected, 30,
                 "both daemons on the router")
        with pytest.raises(ConfigError, match="capture_plan: repeats"):
            alt.run(control.handlers["capture"]({"axis": "X", "capture_plan": {
                "plan_id": "p", "position_index": 0, "positions": 1, "repeat": 0}}))
        rc, out, err = run_main(main, capsys, "capture", "--config", conf, "--axis", "X", "--json")
        assert rc == 0 and json.loads(out)["published"], err      # a single capture, by the daemon
        first = wait_for(lambda: store.recommendations("mcu5x"), 60, "the single capture's recommendation")
        assert "spread" not in first[0]["payload"]["axes"][0]
        # three repeats where X stands: three requests to the daemon, one plan
        rc, out, err = run_main(main, capsys, "capture", "--config", conf, "--axis", "X",
                                "--repeat", "3", "--json")
        doc = json.loads(out)
        assert rc == 0 and doc["published"] and len(doc["captures"]) == 3, err
        ids = [c["capture_id"] for c in doc["captures"]]
        recs = wait_for(lambda: [r for r in store.recommendations("mcu5x")
                                 if r["payload"]["axes"][0].get("spread")], 90,
                        "the plan's recommendation with its spread")
        wait_for(lambda: not store.open_jobs(), 30, "every job done")
        rows = store.recommendations("mcu5x")
        caps = store.captures("mcu5x", "X")
    assert len(rows) == 2, [r["payload"]["reason"] for r in rows]   # the plan tuned once, at its end
    sp = recs[0]["payload"]["axes"][0]["spread"]
    assert sp["sets"] == 3 and sp["capture_ids"] == ids
    assert all(q["n"] == 3 for q in sp["gains"].values()) and {"kpp", "kvp", "kvi"} <= set(sp["gains"])
    assert 0 < sp["coherence_min"] <= sp["coherence_mean"] <= 1
    plans = [c["meta"].get("capture_plan") for c in caps]
    assert plans[0] is None and len({p["plan_id"] for p in plans[1:]}) == 1
    assert [c["plan_id"] for c in caps] == [None] + [plans[1]["plan_id"]] * 3
    # every repeat where the first began (a chirp leaves the axis off its start)
    starts = [c["meta"]["start_position"] for c in caps[1:]]
    assert max(starts) - min(starts) < 1e-5, starts


def test_a_plan_cut_off_by_an_aborted_capture_is_tuned_once_from_what_it_completed(tmp_path):
    # through the cloud daemon (router in-process, 127.0.0.1) and the agent's uploader: a plan of
    # two repeats whose second aborts (the current limit) gives one recommendation, from the first
    from machdr.agent.capture import AxisCapture, new_plan_id, plan_slots
    from machdr.agent.config import AgentConfig
    from machdr.agent.publish import flush
    from machdr.agent.spool import Spool
    from machdr.cloud import config as cloud_config
    from machdr.cloud import service
    from machdr.shared import machine as machines
    from machdr.shared import zconf
    from machdr.simulator.tnc640 import SimulatedTNC640
    from tests.testkit import free_port
    solo = tmp_path / "mcu5x-solo.toml"
    solo.write_text(re.sub(r"(?m)^sync_groups = .*$", "sync_groups = []", (MACHINES / "mcu5x.toml").read_text()))
    m = machines.load(str(solo))
    ep = f"tcp/127.0.0.1:{free_port()}"
    ccfg = cloud_config.parse({"cloud": {"data_dir": str(tmp_path / "data")}, "zenoh": {"listen": [ep]},
                               "monitor": {"summary_s": 3600.0}, "machines": {"mcu5x": {"file": str(solo)}}})
    base = AgentConfig()
    tight = base.model_copy(update={"limits": base.limits.model_copy(update={"current_fraction": 0.1})})
    slots = plan_slots(new_plan_id("mcu5x", "X"), 1, 2)
    results = []
    for slot, cfg in zip(slots, (base, tight)):
        with SimulatedTNC640(m, realism=True, seed=5) as sim:
            results.append(AxisCapture(m, "X", ["velocity", "position"], cfg, duration_s=1.0,
                                       capture_plan=slot).run(sim, tmp_path / "caps"))
    assert not results[0].aborted and results[1].aborted and "current" in results[1].reason
    daemon, parts = service.build(ccfg)
    store, spool = parts["store"], Spool(tmp_path / "spool")
    with running(daemon), zconf.session("client", connect=[ep], connect_timeout_ms=5000) as s:
        wait_for(lambda: parts["ingest"].ingest is not None, 10, "the cloud's ingest")
        spool.add(results[0].path)
        assert all(r.delivered for r in flush(spool, s, "mcu5x", base.upload))
        wait_for(lambda: store.latest_models("mcu5x").get("X") and not store.open_jobs(), 60,
                 "the first capture identified")
        assert store.recommendations("mcu5x") == []        # the plan waits for its second
        spool.add(results[1].path)                           # which comes in aborted
        assert all(r.delivered for r in flush(spool, s, "mcu5x", base.upload))
        rows = wait_for(lambda: store.recommendations("mcu5x"), 60, "the cut-off plan's recommendation")
        wait_for(lambda: not store.open_jobs(), 30, "every job done")
        rows = store.recommendations("mcu5x")
        caps = store.captures("mcu5x", "X")
    assert [c["aborted"] for c in caps] == [False, True]
    assert len(rows) == 1 and "spread" not in rows[0]["payload"]["axes"][0]   # one set: no spread
