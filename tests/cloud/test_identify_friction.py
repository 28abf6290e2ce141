"""Friction-aware identification (issue 18): with ten times the default Coulomb friction and
sensor noise, the table's damping Ct/Mt and the friction itself are still identified, because the
fit models the friction by its describing function (docs/identification.md)."""

from __future__ import annotations

import pytest

from machdr.agent.capture import AxisCapture
from machdr.agent.config import AgentConfig
from machdr.cloud import engine
from machdr.shared import machine

M = machine.load("mcu5x")


def harsh(m, factor: float = 10.0):
    """Every axis with ``factor`` × its Coulomb friction and sensor noise."""
    axes = {}
    for n, a in m.axes.items():
        rz = a.realism
        upd = {k: getattr(rz, k) * factor for k in ("coulomb_friction", "position_noise_nm",
                                                     "speed_noise_rad_s", "current_noise_a")}
        axes[n] = a.model_copy(update={"realism": rz.model_copy(update=upd)})
    return m.model_copy(update={"axes": axes})


@pytest.mark.parametrize("axis", ["X", "Y"])
def test_ct_mt_within_3_percent_at_ten_times_the_friction(axis, tmp_path):
    from machdr.simulator.tnc640 import SimulatedTNC640
    h = harsh(M)
    with SimulatedTNC640(h, realism=True, seed=3) as sim:
        res = AxisCapture(h, axis, ["velocity", "position"], AgentConfig()).run(sim, tmp_path)
    assert not res.aborted, res.reason
    ident = engine.identify_captures(h, [res.written.capture])[0]
    p, rz = h.axes[axis].plant, h.axes[axis].realism
    assert ident.groups["ct_mt"] == pytest.approx(p.ct / p.mt, rel=0.03)
    assert ident.groups["k_mt"] == pytest.approx(p.k / p.mt, rel=0.01)
    assert ident.friction["coulomb"] == pytest.approx(rz.coulomb_friction, rel=0.2)
