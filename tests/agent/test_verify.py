"""After-apply verification: the measured closed position loop against the recommendation's model.

A recommendation computed from the right model verifies; one computed from a wrong model (here the
carried model says the drive is twice as stiff as it is) is caught, so the daemon rolls back."""

import datetime as dt

import pytest

from machdr.agent import config as agent_config
from machdr.agent.verify import verify_applied
from machdr.shared import machine
from machdr.shared.recommendation import AxisModel, AxisRecommendation, LoopPrediction, Recommendation
from machdr.simulator.tnc640 import SimulatedTNC640

MCU = machine.load("mcu5x")


def rec(model_update: dict | None = None) -> Recommendation:
    ax = MCU.axes["X"]
    m = AxisModel.from_axis("X", ax)
    if model_update:
        m = m.model_copy(update=model_update)
    return Recommendation(
        rec_id="v1", machine_id="mcu5x", seq=1,
        created_utc=dt.datetime.now(dt.timezone.utc).isoformat(),
        axes=[AxisRecommendation(axis="X", before=ax.gains, after=ax.gains, model=m,
                                 predicted={"velocity": LoopPrediction(),
                                            "position": LoopPrediction(bw_hz=9.3)})])


@pytest.fixture
def cfg():
    return agent_config.parse({"daemon": {"verify_duration_s": 3.0}})   # default 3 dB


def test_right_model_verifies(tmp_path, cfg):
    drv = SimulatedTNC640(MCU, realism=True, seed=3)
    out = verify_applied(drv, MCU, cfg, rec(), tmp_path, "mcu5x")
    assert out["ok"], out["summary"]
    assert out["axes"][0]["max_error_db"] < 3.0 and out["files"]
    assert out["axes"][0]["tracking"]["ok"] and "following" in out["summary"]


@pytest.mark.parametrize("wrong", [{"kt": 2 * 1.36}, {"jm": 0.0477 / 3, "bm": 5.31 / 3},
                                   {"k": 2.2847e8 / 4}], ids=["kt x2", "Jm/3", "K/4"])
def test_wrong_model_is_a_mismatch(tmp_path, cfg, wrong):
    drv = SimulatedTNC640(MCU, realism=True, seed=3)
    out = verify_applied(drv, MCU, cfg, rec(wrong), tmp_path, "mcu5x")
    assert not out["ok"] and out["summary"].startswith("MISMATCH")
    assert out["axes"][0]["max_error_db"] > 3.0


def test_verified_on_the_recording_just_made_as_on_the_file(tmp_path, cfg):
    """The comparison uses the capture as recorded (not read back from its file): the same
    figures either way, and the file is spooled once, with its writer's sha256."""
    from machdr.agent.spool import Spool
    from machdr.agent.verify import compare
    from machdr.shared import capturefile
    drv = SimulatedTNC640(MCU, realism=True, seed=3)
    spool = Spool(tmp_path / "spool")
    out = verify_applied(drv, MCU, cfg, rec(), tmp_path, "mcu5x", spool)
    path = out["files"][0]
    c = capturefile.read(path)
    ex = c.meta.excitation["position"]
    again = compare(rec().axes[0], c.recordings["position"], c.meta.start_position,
                    cfg.daemon.verify_tolerance_db, f0_hz=ex.f0_hz, f1_hz=ex.f1_hz)
    frf_part = {k: v for k, v in out["axes"][0].items() if k != "tracking"}
    assert frf_part == {**again, "ok": out["axes"][0]["ok"]} and again["ok"]
    [entry] = spool.pending()
    assert entry.manifest.sha256 == capturefile.sha256_file(path)
