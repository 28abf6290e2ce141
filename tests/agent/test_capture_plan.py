"""The capture plan (`capture --plan`, repeated `--position-mm`, `--repeat N`, `--payload-kg`):
real simulator captures at the travel's ends (inset inside the envelope) and middle, each a
normal capture file with its position and payload in its metadata; positions outside the
envelope refused in one line before anything moves."""

from __future__ import annotations

import json

import pytest

from machdr.agent.capture import PLAN_INSET, AxisCapture, Start, plan_positions
from machdr.agent.config import AgentConfig
from machdr.agent.safety import Envelope
from machdr.shared import capturefile, machine
from machdr.shared.errors import ConfigError
from machdr.simulator.tnc640 import SimulatedTNC640

from tests.testkit import cli

M = machine.load("mcu5x")
CFG = AgentConfig()


def test_the_plan_is_the_usable_travels_ends_inset_and_its_middle():
    y = M.axes["Y"]
    job = AxisCapture(M, "Y", ["velocity", "position"], CFG, duration_s=1.0)
    lo, mid, hi = plan_positions(job, Start(y.gains, 0.0))
    env = Envelope.of("Y", y, CFG.limits, 0.0)
    inset = PLAN_INSET * (env.travel_hi - env.travel_lo)        # 5 % of ±295 mm: 29.5 mm
    assert lo == pytest.approx(env.travel_lo + inset) and hi == pytest.approx(env.travel_hi - inset)
    assert mid == pytest.approx(0.0) and env.travel_lo < lo < mid < hi < env.travel_hi
    with pytest.raises(ConfigError, match="no travel"):         # C turns endlessly: no ends
        plan_positions(AxisCapture(M, "C", ["velocity"], CFG), Start(M.axes["C"].gains, 0.0))


def test_plan_with_repeats_captures_at_the_ends_and_middle_with_positions_in_the_files(tmp_path):
    r = cli("machdr-agent", "capture", "--axis", "Y", "--plan", "--repeat", "2", "--duration-s", "0.5",
            "--payload-kg", "40", "--out", str(tmp_path), "--no-publish", "--json")
    doc = json.loads(r.stdout)
    assert not doc["aborted"] and len(doc["files"]) == len(doc["captures"]) == 6
    metas = [capturefile.read(f).meta for f in doc["files"]]
    got = [round(m.start_position * 1e3, 1) for m in metas]
    assert got == [-265.5, -265.5, 0.0, 0.0, 265.5, 265.5], got
    assert [c["position_mm"] for c in doc["captures"]] == pytest.approx([m.start_position * 1e3 for m in metas])
    assert all(m.payload_kg == 40.0 and m.axis == "Y" and not m.aborted for m in metas)
    assert len({m.capture_id for m in metas}) == 6
    # one plan id; each capture's place in the plan (the cloud's rule for repeats)
    assert len({m.capture_plan.plan_id for m in metas}) == 1
    assert [(m.capture_plan.position_index, m.capture_plan.repeat) for m in metas] == \
        [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    assert all((m.capture_plan.positions, m.capture_plan.repeats) == (3, 2) for m in metas)


def test_repeat_alone_captures_where_the_axis_stands(tmp_path):
    r = cli("machdr-agent", "capture", "--axis", "X", "--loop", "position", "--repeat", "2",
            "--duration-s", "0.3", "--out", str(tmp_path), "--no-publish", "--json")
    metas = [capturefile.read(f).meta for f in json.loads(r.stdout)["files"]]
    assert [m.start_position for m in metas] == pytest.approx([0.0, 0.0], abs=1e-6)
    assert [(p.position_index, p.positions, p.repeat, p.repeats) for p in
            (m.capture_plan for m in metas)] == [(0, 1, 0, 2), (0, 1, 1, 2)]


def test_positions_outside_the_envelope_are_refused_in_one_line_before_anything_moves(tmp_path):
    r = cli("machdr-agent", "capture", "--axis", "Y", "--position-mm", "100", "--position-mm", "298",
            "--out", str(tmp_path), "--no-publish", check=False)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "298.000 mm is outside the usable travel [-295.000, 295.000] mm" in r.stderr
    assert "hint:" in r.stderr and not list(tmp_path.iterdir())    # not even the first was captured
    r = cli("machdr-agent", "capture", "--axis", "Y", "--plan", "--position-mm", "1", "--no-publish",
            check=False)
    assert r.returncode != 0 and "--plan chooses the positions itself" in r.stderr
    r = cli("machdr-agent", "capture", "--axis", "A", "--payload-kg", "5", "--no-publish", check=False)
    assert r.returncode != 0 and "no table mass" in r.stderr


def test_a_capture_without_payload_keeps_its_metadata_shape(tmp_path):
    from machdr.shared.messages import CaptureMeta
    with SimulatedTNC640(M) as sim:
        meta = capturefile.read(AxisCapture(M, "X", ["position"], CFG, duration_s=0.3).run(sim, tmp_path).path).meta
    assert "payload_kg" not in meta.model_dump(mode="json") and meta.payload_kg is None
    assert "capture_plan" not in meta.model_dump(mode="json") and meta.capture_plan is None
    loaded = meta.model_copy(update={"payload_kg": 12.5}).model_dump_json()
    assert CaptureMeta.model_validate_json(loaded).payload_kg == 12.5
