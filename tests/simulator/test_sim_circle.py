"""The virtual circle test (ISO 230-4 style) against the linear model: without friction the
simulated radial deviation is the model's; with friction the quadrant glitches appear at the four
reversals and are reported."""

from __future__ import annotations

import pytest

from machdr.simulator.cli import virtual_circle

from tests.simulator.simhelp import MCU5X, only_realism, with_axis

# the simulator and the linear model (machine-file plant, PI as the simulator integrates it)
# agree on the radial figures within 0.2 % or 0.1 um, whichever is larger (measured: 0.01 um)
REL, ABS_UM = 0.002, 0.1


def linear(plane: str):
    """MCU-5X without the current limits of the plane's axes: the linear case."""
    m = MCU5X
    for a in plane:
        m = with_axis(m, a, current_limit_a=None)
    return m


def friction(m, plane: str, newton: float):
    """Coulomb friction only (no noise, no quantisation) on the plane's axes."""
    for a in plane:
        m = only_realism(m, a, coulomb_friction=newton)
    return m


@pytest.mark.parametrize("plane, radius_mm, feed_mm_min", [("XY", 10.0, 500.0), ("XY", 10.0, 6000.0),
                                                           ("XZ", 150.0, 4000.0)])
def test_without_friction_the_simulated_circle_is_the_linear_model(plane, radius_mm, feed_mm_min):
    d = virtual_circle(linear(plane), plane, radius_mm=radius_mm, feed_mm_min=feed_mm_min,
                       periods=1, realism=False)
    lm = d["linear_model"]
    assert d["feed_mm_min"] == feed_mm_min and d["radius_mm"] == radius_mm
    for k in ("max_radial_um", "min_radial_um", "roundness_um", "mean_radial_um"):
        assert d[k] == pytest.approx(lm[k], rel=REL, abs=ABS_UM), k
    for a in plane:   # each axis's following error is the model's R·|1 − T|
        assert 1e3 * d["tracking_max_mm"][a] == pytest.approx(lm["axes"][a]["following_um"],
                                                              rel=REL, abs=ABS_UM)
    assert all(abs(g["height_um"]) < 0.01 for g in d["quadrant_glitches"])
    assert abs(lm["min_radial_um"]) > 1.0     # a test that says something: the lag is visible


def test_with_friction_the_glitches_appear_at_the_reversals():
    plane = "XY"
    m = friction(linear(plane), plane, 500.0)
    d = virtual_circle(m, plane, radius_mm=10.0, feed_mm_min=3000.0, periods=1, realism=True)
    g = d["quadrant_glitches"]
    assert [(x["axis"], x["reversal_deg"]) for x in g] == [("X", 0.0), ("Y", 90.0), ("X", 180.0),
                                                           ("Y", 270.0)]
    for x in g:   # outward, just after (or at) the reversal
        assert x["height_um"] > 2.0
        past = (x["angle_deg"] - x["reversal_deg"] + 180) % 360 - 180
        assert -10 <= past <= 30
    # the spikes are what friction adds to the linear figures
    assert d["max_radial_um"] > d["linear_model"]["max_radial_um"]
    assert d["roundness_um"] == pytest.approx(d["linear_model"]["roundness_um"], abs=20.0)


def test_the_default_friction_glitches_are_reported_and_small():
    """The MCU-5X's 20 N: spikes of about 0.3 um (X) and 1 um (Y), the tables' spring-back
    2Fc/k (0.18 and 0.57 um) ringing their modes, but not zero."""
    d = virtual_circle(MCU5X, "XY", radius_mm=10.0, feed_mm_min=3000.0, periods=1, seed=1)
    heights = [x["height_um"] for x in d["quadrant_glitches"]]
    assert len(heights) == 4 and all(0.05 < h < 5 for h in heights), heights


def _heights(m, plane="XY", gains=None) -> dict[str, float]:
    d = virtual_circle(m, plane, gains, radius_mm=10.0, feed_mm_min=6000.0, periods=1, seed=1)
    out: dict[str, float] = {}
    for g in d["quadrant_glitches"]:
        out[g["axis"]] = max(out.get(g["axis"], 0.0), abs(g["height_um"]))
    return out


def _stiff(m, plane: str, factor: float):
    for a in plane:
        m = with_axis(m, a, plant={**m.axes[a].plant.model_dump(), "k": factor * m.axes[a].plant.k})
    return m


def test_the_glitch_grows_with_the_friction_force_as_the_screw_compliance_says():
    """Friction on the table behind a screw of stiffness k: at the reversal the table springs
    back by 2Fc/k and rings at its lightly damped mode, so the spike is proportional to Fc and
    1-2.5 × 2Fc/k (measured on Y 1.76 ×: 2.5, 5.0, 10.0 um at 50, 100, 200 N; X 0.74, 1.43,
    2.53 um: the tanh's width v_eps grows with Fc, a slower switch rings X's mode less)."""
    h = {fc: _heights(friction(linear("XY"), "XY", fc)) for fc in (50.0, 100.0, 200.0)}
    for a in "XY":
        assert h[100.0][a] == pytest.approx(2 * h[50.0][a], rel=0.1)
        assert h[200.0][a] == pytest.approx(4 * h[50.0][a], rel=0.2)
        bound_um = 1e6 * 2 * 100.0 / MCU5X.axes[a].plant.k
        assert 1.0 < h[100.0][a] / bound_um < 2.5, (a, h[100.0][a], bound_um)


def test_the_coulomb_feedforward_removes_the_spike_of_friction_the_motor_feels():
    """On a rigid coupling (k × 1000) the spike is the motor's: the right coulomb_ff removes
    >= 5x of it (measured 33x); on the MCU-5X's own screws it stays (see docs/simulator.md)."""
    for k_factor, least in ((1000.0, 5.0), (1.0, None)):
        m = _stiff(friction(linear("XY"), "XY", 100.0), "XY", k_factor)
        ff = {a: m.axes[a].gains.update(coulomb_ff=100.0 * m.axes[a].r_m_rad / m.axes[a].kt)
              for a in "XY"}
        off, on = _heights(m), _heights(m, gains=ff)
        for a in "XY":
            if least:
                assert on[a] < off[a] / least, (a, off[a], on[a])
            else:
                assert on[a] == pytest.approx(off[a], rel=0.1), (a, off[a], on[a])


def test_the_glitch_floor_is_the_speed_quantisation():
    """Without friction the measure still finds ~0.3 um on the MCU-5X: the motor encoder's
    2^20 counts give a speed resolution of 0.06 rad/s (one count a sample), whose error repeats
    each revolution (the same for every noise seed); with 2^23 counts it is ~0.01 um."""
    plane = "XY"
    coarse = linear(plane)
    for a in plane:
        coarse = only_realism(coarse, a, encoder_counts_per_rev=2**20)
    fine = linear(plane)
    for a in plane:
        fine = only_realism(fine, a, encoder_counts_per_rev=2**23)
    assert 0.1 < max(_heights(coarse).values()) < 0.6
    assert max(_heights(fine).values()) < 0.05
