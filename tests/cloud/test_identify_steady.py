"""Constant-speed segments (docs/identification.md, "Constant speeds"): a capture that ran them
identifies the viscous damping Be and the Coulomb friction Fc within a stated tolerance of the
simulator's truth where the friction dwarfs the damping in the chirps; an axis without friction
gets Fc ≈ 0; and a capture without them (the old format) identifies exactly as before."""

from __future__ import annotations

import json

import pytest

from machdr.agent.capture import AxisCapture
from machdr.agent.config import AgentConfig
from machdr.cloud import engine
from machdr.shared import capturefile, machine
from machdr.simulator.tnc640 import SimulatedTNC640

M = machine.load("mcu5x")


def with_realism(m, **upd):
    """Every axis with its realism settings replaced by ``upd`` (factors applied by the caller)."""
    axes = {n: a.model_copy(update={"realism": a.realism.model_copy(update=upd)})
            for n, a in m.axes.items()}
    return m.model_copy(update={"axes": axes})


def capture(m, axis, tmp_path, cfg=None, seed=3):
    with SimulatedTNC640(m, realism=True, seed=seed) as sim:
        res = AxisCapture(m, axis, ["velocity", "position"], cfg or AgentConfig(),
                          duration_s=4.0).run(sim, tmp_path)
    assert not res.aborted, res.reason
    return capturefile.read(res.path)


def truth(m, axis):
    ax = m.axes[axis]
    r2 = ax.r_m_rad ** 2 if ax.kind == "linear" else 0.0
    return ax.plant.bm + (ax.plant.ct or 0.0) * r2, ax.realism.coulomb_friction


@pytest.mark.parametrize("axis, factor, be_tol, fc_tol", [
    ("A", 1.0, 0.02, 0.02),     # Fc = 50 N·m: 4·Fc/(π·V) ≈ 490 N·m·s/rad against Be = 84
    ("X", 10.0, 0.002, 0.10),   # 200 N on the table (the segments alone: within 4σ, ~2 %)
])
def test_segments_identify_be_and_fc_where_friction_is_big(axis, factor, be_tol, fc_tol, tmp_path):
    m = with_realism(M, coulomb_friction=M.axes[axis].realism.coulomb_friction * factor)
    cap = capture(m, axis, tmp_path)
    assert cap.steady is not None and cap.meta.steady is not None
    ident = engine.identify_captures(m, [cap])[0]
    be, fc = truth(m, axis)
    assert ident.effective["bm"] == pytest.approx(be, rel=be_tol)
    assert ident.friction["coulomb"] == pytest.approx(fc, rel=fc_tol)
    st = ident.friction["steady"]
    assert st["be"] == pytest.approx(be, abs=4 * st["be_stderr"] + 1e-3 * be)
    assert st["coulomb"] == pytest.approx(fc, abs=4 * st["coulomb_stderr"] + 1e-3 * fc)


def test_an_axis_without_friction_gets_none(tmp_path):
    m = with_realism(M, coulomb_friction=0.0)
    ident = engine.identify_captures(m, [capture(m, "A", tmp_path)])[0]
    be, _ = truth(m, "A")
    assert ident.effective["bm"] == pytest.approx(be, rel=0.02)
    assert abs(ident.friction["coulomb"]) < 4 * ident.friction["stderr"] + 0.2   # N·m, of 50


# Identified by the code before the segments existed (main at 5a72e72), same captures
# (seed 3, default settings, 4 s chirps): an old file must identify exactly so.
BEFORE = {
    "A": {"je": 52.55706938658133, "be": 70.47449681771852, "coulomb": 52.11224804294283,
          "fit_error": 0.0033901332183560694},
    "Y": {"je": 0.17927445685930066, "be": 6.592198029442361, "coulomb": 19.955723104728644,
          "fit_error": 0.004166901994077319, "resonance_hz": 53.33061971587212},
}


@pytest.mark.parametrize("axis", ["A", "Y"])
def test_a_capture_without_segments_identifies_as_before(axis, tmp_path):
    cfg = AgentConfig.model_validate({"excitation": {"steady": {"enabled": False}}})
    cap = capture(M, axis, tmp_path, cfg)
    assert cap.steady is None and cap.meta.steady is None and cap.end.steady is None
    meta = json.loads(cap.meta.model_dump_json())
    assert "steady" not in meta and "steady" not in json.loads(cap.end.model_dump_json())
    ident = engine.identify_captures(M, [cap])[0]
    got = {"je": ident.effective["jm"], "be": ident.effective["bm"],
           "coulomb": ident.friction["coulomb"], "fit_error": ident.fit_error}
    if ident.resonance_hz:
        got["resonance_hz"] = ident.resonance_hz
    assert got == pytest.approx(BEFORE[axis], rel=1e-9)
    assert set(ident.friction) == {"coulomb", "stderr", "unit"}
