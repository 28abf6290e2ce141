"""After-apply verification of the tracking: the circle test's sine on one axis with its
feedforward running, measured against the recommendation's model (a least-squares sine fit)."""

import math

import numpy as np
import pytest

from machdr.agent import config as agent_config
from machdr.agent.safety import Envelope
from machdr.agent.verify import tracking_amplitude, tracking_run, tracking_verdict
from machdr.shared import frf, machine
from machdr.shared.recommendation import AxisModel, AxisRecommendation, TrackingPrediction
from machdr.simulator.tnc640 import SimulatedTNC640

MCU = machine.load("mcu5x")
CFG = agent_config.parse({})


def test_sine_ratio_is_exact_for_a_steady_sine_with_offset_and_harmonics():
    fs, w = 1000.0, 2 * math.pi * 1.7          # 4.3 periods: not whole
    t = np.arange(2530) / fs
    u = 3.0 * np.cos(w * t) - 3.0
    want = 0.93 * np.exp(-0.2j)
    y = np.real(3.0 * want * np.exp(1j * w * t)) + 0.4 + 0.05 * np.sign(np.sin(3 * w * t + 0.3))
    assert frf.sine_ratio(u, y, w, fs) == pytest.approx(want, abs=2e-3)
    # without the harmonic, to rounding
    y = np.real(3.0 * want * np.exp(1j * w * t)) + 0.4
    assert frf.sine_ratio(u, y, w, fs) == pytest.approx(want, abs=1e-9)


def test_verdict_compares_following_error_within_tolerance_and_floor():
    t_pred = 1 - 0.05j
    ok = tracking_verdict(1 - 0.053j, t_pred, 0.01, tol=0.10, floor=5e-6)
    bad = tracking_verdict(1 - 0.07j, t_pred, 0.01, tol=0.10, floor=5e-6)
    turned = tracking_verdict(1 - 0.05 * np.exp(0.3j) * 1j, t_pred, 0.01, tol=0.10, floor=5e-6)
    assert ok["ok"] and not bad["ok"] and not turned["ok"]    # the same amplitude, 17° apart
    assert ok["following_um"]["predicted"] == pytest.approx(500.0)


def test_amplitude_shrinks_to_the_travel_left_and_picks_the_roomier_side():
    ax = MCU.axes["X"]
    lo, hi = ax.travel_si
    unit = {"following_error": np.array([0.0]), "current_a": np.array([0.0])}
    env = Envelope.of("X", ax, CFG.limits, hi - 0.004)           # 4 mm from the top end
    amp, sign = tracking_amplitude(env, unit, 0.010, hi - 0.004)
    assert sign == -1.0 and amp == pytest.approx(0.010)           # room below: the full radius
    env = Envelope.of("X", ax, CFG.limits, lo + 0.004)
    amp, sign = tracking_amplitude(env, unit, 0.010, lo + 0.004)
    assert sign == 1.0 and amp == pytest.approx(0.010)
    mid = 0.5 * (lo + hi)
    tight = ax.model_copy(update={"travel_mm": [mid * 1e3 - 6.0, mid * 1e3 + 6.0]})
    env = Envelope.of("X", tight, CFG.limits, mid)
    amp, _ = tracking_amplitude(env, unit, 0.010, mid)
    assert amp < 0.45 * 0.006 + 1e-12                              # 6 mm less the margin, × 0.45


def _settings(axis: str):
    ax = MCU.axes[axis]
    je = ax.plant.jm + ax.plant.mt * ax.r_m_rad ** 2
    return ax.gains.update(vel_ff=1.0, acc_ff=0.8 * je / ax.kt, ff_time_s=0.002)


def _run(axis: str, model: AxisModel):
    g = _settings(axis)
    pred = TrackingPrediction(radius_mm=10.0, feed_mm_min=6000.0)
    ra = AxisRecommendation(axis=axis, before=MCU.axes[axis].gains, after=g, model=model,
                            predicted={"tracking": pred})
    with SimulatedTNC640(MCU, realism=True, seed=5) as sim:
        sim.write_gains(axis, g)
        out = tracking_run(sim, MCU, CFG, ra)
        assert sim.read_gains(axis).same(g)                        # the run changes no setting
    return out


def test_the_right_model_verifies_with_feedforward_running():
    out = _run("Y", AxisModel.from_axis("Y", MCU.axes["Y"]))
    assert out["ok"], out
    f = out["following_um"]
    assert f["measured"] == pytest.approx(f["predicted"], rel=0.05)
    assert f["predicted"] < 600                                    # the feedforward is running
    assert out["freq_hz"] == pytest.approx(0.1 / 0.01 / (2 * math.pi))


@pytest.mark.parametrize("wrong", [{"jm": 3.0}, {"bm": 3.0}, {"kt": 2.0}], ids=["Jm x3", "Bm x3", "kt x2"])
def test_a_feedforward_built_on_a_wrong_model_is_a_mismatch(wrong):
    m = AxisModel.from_axis("Y", MCU.axes["Y"])
    m = m.model_copy(update={k: f * getattr(m, k) for k, f in wrong.items()})
    out = _run("Y", m)
    assert not out["ok"], out
    assert out["difference_um"] > 0.10 * out["following_um"]["predicted"]
