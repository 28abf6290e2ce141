"""A recommendation that moves no gain by [tuning] min_change or more is recorded, not sent.

The cloud's real components (service.build) host the router on 127.0.0.1; captures arrive
through the agent's uploader (spool → Zenoh → ingest), the agent's "applied" report through the
audit key, and a plain subscriber on the recommendation keys stands for the agent. X is tuned
without a step limit, so after the agent applies it, a re-capture at the new gains tunes to
(almost) the same gains: Kpp moves a few 0.01 %, the issue's "Kvp 52.85 → 52.85".
"""

from __future__ import annotations

import time
import uuid

import pytest

from machdr.agent.config import AgentConfig
from machdr.agent.publish import flush
from machdr.agent.spool import Spool
from machdr.cloud import config as cloud_config
from machdr.cloud import service
from machdr.shared import machine as machines
from machdr.shared import topics, zconf
from machdr.shared.recommendation import AuditReport, Recommendation

from tests.cloud import tunekit
from tests.testkit import free_port, running, wait_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def modelled(tmp_path_factory):
    return tunekit.build(tmp_path_factory.mktemp("nochange"))


def test_a_near_no_op_is_stored_as_no_change_and_not_published(modelled, tmp_path):
    data = tunekit.copy(modelled, tmp_path / "data")
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = cloud_config.parse({"cloud": {"data_dir": str(data)}, "zenoh": {"listen": [ep]},
                              "monitor": {"summary_s": 3600.0},
                              "machines": {"mcu5x": {"file": str(data / "mcu5x-ungrouped.toml")}},
                              "tuning": {"max_step_ratio": None}})
    assert cfg.tuning.min_change == 0.01   # the default: 1 %
    m = machines.load(str(data / "mcu5x-ungrouped.toml"))
    daemon, parts = service.build(cfg)
    store, spool = parts["store"], Spool(tmp_path / "spool")
    got: list[Recommendation] = []
    with running(daemon), zconf.session("client", connect=[ep], connect_timeout_ms=5000) as s:
        wait_for(lambda: parts["ingest"].ingest is not None and parts["agents"]._subs, 10,
                 "the cloud's subscriptions")
        sub = s.declare_subscriber(topics.recommendations("mcu5x"),
                                   lambda smp: got.append(Recommendation.from_bytes(smp.payload.to_bytes())))
        time.sleep(0.3)

        def upload(axis, gains=None, seed=7):
            res = tunekit.capture(m, axis, tmp_path / "caps", gains, seed)
            spool.add(res.path)
            (r,) = flush(spool, s, "mcu5x", AgentConfig().upload)
            assert r.delivered, r.note
            return res.capture_id

        try:
            upload("X")                                     # a real change: published
            first = wait_for(lambda: got[:1], 60, "the first recommendation")[0]
            a = first.axes[0]
            assert first.seq == 1 and a.after.kpp > 1.5 * a.before.kpp
            report = AuditReport(change_id=uuid.uuid4().hex, machine_id="mcu5x", at=time.time(),
                                 axis="X", action="applied", rec_id=first.rec_id,
                                 before=a.before.model_dump(), after=a.after.model_dump(),
                                 reason="auto policy: every check passed")
            s.put(topics.audit("mcu5x", report.change_id), report.to_bytes())
            wait_for(lambda: store.changes("mcu5x"), 10, "the applied change in the history")

            upload("X", a.after, seed=8)                    # at the applied gains: no change
            second = wait_for(lambda: [r for r in store.recommendations("mcu5x")
                                       if r["rec_id"] != first.rec_id], 60, "the second tune")[0]
            assert second["status"] == "no_change", second["status"]
            p = second["payload"]["axes"][0]
            assert all(abs(p["after"][k] / p["before"][k] - 1) < 0.01 for k in ("kpp", "kvp", "kvi"))
            hist = [e for e in store.history("mcu5x") if e["id"] == second["rec_id"]]
            assert hist and hist[0]["detail"]["status"] == "no_change"

            upload("Z")                                     # another real change: published
            wait_for(lambda: len(got) >= 2, 60, "the Z recommendation")
            time.sleep(1.0)                                 # anything late would be here by now
        finally:
            sub.undeclare()
    assert [(r.axes[0].axis, r.seq) for r in got] == [("X", 1), ("Z", 3)]
    assert second["rec_id"] not in {r.rec_id for r in got} and second["seq"] == 2
    # the report and the dashboard's tuning view describe what was sent (and applied)
    from machdr.cloud.dashboard import views
    from machdr.cloud.report import _latest_rec
    st = type(store)(data / "history.db")
    assert _latest_rec(st, "mcu5x", "X")[0]["rec_id"] == first.rec_id
    x = next(a for a in views.tuning(st, m, "mcu5x", None)["axes"] if a["axis"] == "X")
    assert x["recommended"]["rec_id"] == first.rec_id
    st.close()


@pytest.mark.parametrize("value", [-0.01, 1.0, float("nan"), "1%"])
def test_min_change_must_be_a_fraction(value):
    from machdr.shared.errors import ConfigError
    with pytest.raises(ConfigError, match="tuning.min_change"):
        cloud_config.parse({"tuning": {"min_change": value}})


def test_every_gain_counts_and_a_zero_gain_that_moves_is_a_change():
    from machdr.cloud.pipeline import largest_change
    from machdr.shared.machine import Gains
    from machdr.shared.recommendation import AxisModel, AxisRecommendation, LoopPrediction
    m = machines.load("mcu5x")

    def rec(*moves):
        return Recommendation(rec_id="r1", machine_id="mcu5x", seq=1, created_utc="2026-12-17",
                              axes=[AxisRecommendation(
                                  axis=a, before=Gains(**b), after=Gains(**n),
                                  model=AxisModel.from_axis(a, m.axes[a]),
                                  predicted={lp: LoopPrediction() for lp in ("velocity", "position")})
                                  for a, b, n in moves])
    g = {"kpp": 40.0, "kvp": 10.0, "kvi": 1000.0}
    assert largest_change(rec(("X", g, g))) == 0.0
    assert largest_change(rec(("X", g, g), ("Y", g, {**g, "kvi": 1020.0}))) == pytest.approx(0.02)
    assert largest_change(rec(("X", {**g, "kvi": 0.0}, {**g, "kvi": 1.0}))) == float("inf")
