"""The whole loop on the mcu5x rig: `machdr-agent capture` through the LinuxCNC driver, a capture
`machdr-cloud identify` accepts with the rig's plant within the issue's targets, a tuned
recommendation applied (read back through halcmd), verified, and rolled back."""

from __future__ import annotations

import json
import math

import pytest

from machdr.agent import apply as applying
from machdr.agent.audit import AuditLog
from machdr.agent.config import AgentConfig
from machdr.agent.drivers import open_driver
from machdr.agent.policy import Policy, check
from machdr.agent.verify import verify_applied
from machdr.shared import machine

from .rigkit import cli, getp, needs_linuxcnc, rig

pytestmark = [pytest.mark.slow, needs_linuxcnc]

MCU = machine.load("mcu5x")


def truth(axis) -> dict[str, float]:
    """The identifiable groups of a linear axis's plant (docs/identification.md)."""
    p, r2 = axis.plant, axis.r_m_rad ** 2
    return {"je": p.jm + p.mt * r2, "be": p.bm + p.ct * r2, "k_mt": p.k / p.mt, "ct_mt": p.ct / p.mt}


def measured(doc: dict) -> dict[str, float]:
    wn = 2 * math.pi * doc["resonance_hz"]
    return {"je": doc["effective"]["jm"], "be": doc["effective"]["bm"], "k_mt": wn * wn,
            "ct_mt": 2 * doc["damping_ratio"] * wn}


def errors(doc: dict, axis) -> dict[str, float]:
    t, m = truth(axis), measured(doc)
    return {k: m[k] / t[k] - 1 for k in t}


TARGETS = {"je": 0.01, "be": 0.01, "k_mt": 0.02, "ct_mt": 0.02}


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("lcnc")
    (root / "agent.toml").write_text('[agent]\nmachine = "mcu5x"\ndriver = "linuxcnc"\n')
    with rig("mcu5x", root / "rig") as doc:
        r = cli("agent", "capture", "--axis", "X", "-c", str(root / "agent.toml"), "--no-publish",
                "--duration-s", "6", "--out", str(root / "captures"), "--json")
        assert r.returncode == 0, r.stderr
        cap = json.loads(r.stdout)
        ident = cli("cloud", "identify", *cap["files"], "--machine", "mcu5x", "--json")
        assert ident.returncode == 0, ident.stderr
        yield {"root": root, "rig": doc, "capture": cap, "models": json.loads(ident.stdout)}


def test_capture_is_complete_and_identified_within_the_targets(session):
    cap = session["capture"]
    assert not cap["aborted"], cap["reason"]
    from machdr.shared import capturefile
    c = capturefile.read(cap["files"][0])
    assert c.meta.driver == "linuxcnc" and c.meta.sample_rate_hz == 10_000.0
    assert {lp: len(c.recordings[lp]) for lp in ("velocity", "position")} == {"velocity": 60_000,
                                                                                "position": 60_000}
    (doc,) = session["models"]
    err = errors(doc, MCU.axes["X"])
    print("mcu5x X identification error:", {k: f"{100 * v:+.3f} %" for k, v in err.items()},
          "fit error", doc["fit_error"])
    assert doc["fit_error"] < 0.02
    for k, tol in TARGETS.items():
        assert abs(err[k]) < tol, (k, err)


def test_recommendation_applied_read_back_verified_and_rolled_back(session, tmp_path):
    from machdr.cloud import design, engine
    m = MCU
    models = engine.identify_files(m, session["capture"]["files"])
    found = engine.tune_machine(m, models, structure="p-pi", circle=False, max_step_ratio=2.0)
    rec = design.recommendation(found, seq=1, reason="rig test")
    cfg = AgentConfig.model_validate({"agent": {"driver": "linuxcnc"},
                                      "daemon": {"verify_duration_s": 3.0}})
    drv = open_driver("linuxcnc", m, cfg)
    try:
        before = drv.read_gains("X")
        assert check(m, rec, {"X": before}, Policy()) == {}
        (ra,) = rec.axes
        assert not ra.after.same(before)
        audit = AuditLog(tmp_path / "audit.db", "mcu5x")
        res = applying.apply(drv, audit, {"X": ra.after}, rec_id=rec.rec_id, reason="test")
        assert res.applied, res.reason
        r = m.axes["X"].r_m_rad
        assert getp("pid-x-vel.Pgain") == pytest.approx(ra.after.kvp, rel=5e-7)
        assert getp("pid-x-vel.Igain") == pytest.approx(ra.after.kvi, rel=5e-7)
        assert getp("pid-x-pos.Pgain") == pytest.approx(ra.after.kpp / r, rel=5e-7)
        out = verify_applied(drv, m, cfg, rec, tmp_path / "verify", "mcu5x")
        print("verification:", out["summary"])
        assert out["ok"], out["summary"]
        applying.restore(drv, audit, {"X": before}, rec_id=rec.rec_id, reason="rollback")
        assert getp("pid-x-vel.Pgain") == pytest.approx(before.kvp, rel=5e-7)
        assert getp("pid-x-pos.Pgain") == pytest.approx(before.kpp / r, rel=5e-7)
        assert drv.read_gains("X").same(before)
        audit.close()
    finally:
        drv.close()
