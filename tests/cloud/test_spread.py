"""The run-to-run spread (issue 18): the statistics against known numbers, the spread in the
recommendation (absent with one capture set), in `machdr-cloud tune --json` from real repeated
simulator captures, and in the report's HTML with the worst case of a robust design."""

from __future__ import annotations

import json
import math

import pytest

from machdr.agent.capture import AxisCapture
from machdr.agent.config import AgentConfig
from machdr.cloud import design as designs
from machdr.cloud import engine, spread
from machdr.cloud.identification import Identification
from machdr.shared import machine
from machdr.shared.gains import Gains
from machdr.shared.recommendation import AxisRecommendation, Spread
from machdr.simulator.tnc640 import SimulatedTNC640

from tests.testkit import cli

M = machine.load("mcu5x")


def test_quantity_against_known_numbers():
    q = spread.quantity([1.0, 2.0, 3.0, 4.0], target=0.5)
    assert q.n == 4 and q.mean == 2.5 and q.std == pytest.approx(math.sqrt(5 / 3))
    assert q.rel_std == pytest.approx(math.sqrt(5 / 3) / 2.5) and q.rel_range == pytest.approx(1.2)
    assert q.exceeded                                     # 120 % > 50 %
    assert spread.quantity([7.0, None, float("nan")]) is None      # one finite value: no spread
    assert spread.quantity([0.0, 0.0]).rel_std is None


def _ident(mode_hz: float, je: float, coh_min: float) -> Identification:
    return Identification(axis="Y", kind="linear", gains=Gains(kpp=32, kvp=10, kvi=1000),
                          params={"jm": 0.01, "bm": 0.02, "mt": 250.0, "ct": 900.0, "k": 3e7},
                          stderr={}, effective={"jm": je, "bm": 0.03}, fit_error=0.01,
                          coherence_mean=0.9, coherence_min=coh_min, resonance_hz=mode_hz,
                          damping_ratio=0.05)


def test_spread_of_synthetic_sets_with_known_std_and_the_targets():
    modes = [50.0, 50.1, 49.9, 50.2, 49.8]                  # std 0.1581 Hz, range 0.8 %
    ids = [_ident(f, 0.02 + 1e-5 * i, 0.2 + 0.1 * i) for i, f in enumerate(modes)]
    gains = [Gains(kpp=40.0 * (1 + 0.001 * i), kvp=12.0, kvi=600.0 * (1 + 0.004 * i)) for i in range(5)]
    sp = spread.spread_of("Y", ids, gains, position=0.1, capture_ids=list("abcde"))
    assert sp.sets == 5 and sp.position == 0.1 and sp.capture_ids == list("abcde")
    m = sp.params["mode_hz"]
    assert m.n == 5 and m.mean == pytest.approx(50.0) and m.std == pytest.approx(math.sqrt(0.025))
    assert m.rel_range == pytest.approx(0.008) and m.target == 0.005 and m.exceeded
    assert sp.params["je"].std == pytest.approx(1e-5 * math.sqrt(2.5))
    assert sp.params["mt"].std == 0 and not sp.params["mt"].exceeded
    assert sp.gains["kpp"].rel_range == pytest.approx(0.004 / 1.002) and not sp.gains["kpp"].exceeded
    assert sp.gains["kvi"].rel_range == pytest.approx(0.016 / 1.008) and sp.gains["kvi"].exceeded
    assert "vel_ff" not in sp.gains                         # zero in every set: not a setting here
    assert sp.coherence_min == pytest.approx(0.2) and sp.coherence_mean == pytest.approx(0.9)
    assert len(sp.warnings) == 2 and "table mode spreads 0.8 % over 5 capture sets (target ≤ 0.5 %)" in sp.warnings[0]
    assert "Kvi" in sp.warnings[1]


def test_the_recommendation_carries_the_spread_only_where_there_is_one():
    d = engine.tune_machine(M, verify=False, circle=False)
    rec = designs.recommendation(d, seq=1, reason="t")
    assert all("spread" not in a.model_dump(mode="json") for a in rec.axes)
    assert all("spread" not in a for a in d.model_dump(mode="json")["axes"])
    sp = spread.spread_of("Y", [_ident(50.0, 0.02, 0.3), _ident(50.1, 0.02, 0.4)],
                          [Gains(kpp=40, kvp=12, kvi=600)] * 2)
    d2 = spread.with_spread(d, {"Y": sp})
    rec2 = designs.recommendation(d2, seq=1, reason="t")
    y = next(a for a in rec2.axes if a.axis == "Y")
    back = AxisRecommendation.model_validate_json(y.model_dump_json())
    assert back.spread == sp and isinstance(back.spread, Spread)
    assert [a.axis for a in rec2.axes if a.spread] == ["Y"]


@pytest.fixture(scope="module")
def repeats(tmp_path_factory):
    """Three capture sets of Y at one position and one of X (real simulator, 1 s chirps)."""
    out = tmp_path_factory.mktemp("repeats")
    files = []
    for seed in (1, 2, 3):
        with SimulatedTNC640(M, realism=True, seed=seed) as sim:
            files.append(AxisCapture(M, "Y", ["velocity", "position"], AgentConfig(),
                                     duration_s=1.0).run(sim, out).path)
    with SimulatedTNC640(M, realism=True, seed=4) as sim:
        files.append(AxisCapture(M, "X", ["velocity", "position"], AgentConfig(), duration_s=1.0).run(sim, out).path)
    return [str(f) for f in files]


def test_tune_json_from_repeated_captures_has_the_spread_and_the_report_shows_it(repeats):
    r = cli("machdr-cloud", "tune", *repeats, "--structure", "p-pi", "--no-simulate", "--no-verify", "--json")
    axes = {a["axis"]: a for a in json.loads(r.stdout)["axes"]}
    assert "spread" not in axes["X"]                          # captured once
    sp = axes["Y"]["spread"]
    assert sp["sets"] == 3 and len(sp["capture_ids"]) == 3
    assert set(sp["params"]) >= {"je", "be", "mt", "ct", "k", "mode_hz", "damping"}
    assert {"kpp", "kvp", "kvi"} <= set(sp["gains"]) and all(q["n"] == 3 for q in sp["gains"].values())
    assert sp["params"]["mode_hz"]["target"] == 0.005 and sp["gains"]["kpp"]["target"] == 0.01
    assert 0 < sp["coherence_min"] <= sp["coherence_mean"] <= 1
    # the same axis identified from its third set alone is the nominal (the newest)
    nominal = engine.identify_files(M, [repeats[2]])[0]
    assert axes["Y"]["identified"]["params"]["jm"] == pytest.approx(nominal.params["jm"])
    text = cli("machdr-cloud", "tune", *repeats, "--structure", "p-pi", "--no-simulate", "--no-verify").stdout
    assert "spread over 3 capture sets" in text and "coherence γ² min" in text
    from machdr.cloud.reportpage import AxisPart, _axis_html
    html = _axis_html(AxisPart(axis="Y", kind="linear", tuned=axes["Y"],
                               rec={"seq": 1, "rec_id": "r", "created_at": 0.0, "status": "pending"}))
    assert "Run-to-run spread" in html and "3 capture sets at one position" in html
    assert "table mode" in html and "≤ 0.5 %" in html and "≤ 1 %" in html
