"""`machdr-cloud tune` runs every plane's circle test on the simulated machine beside the linear
model's prediction, before and after: the figures are the simulator's own (`machdr-sim circle`)."""

import json

import pytest

from machdr.shared import machine
from machdr.shared.gains import Gains
from machdr.simulator.cli import virtual_circle

from tests.testkit import cli


@pytest.fixture(scope="module")
def doc():
    r = cli("machdr-cloud", "tune", "--machine", "mcu5x", "--no-verify", "--circle-radius-mm", "10",
            "--circle-feed-mm-min", "6000", "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_every_plane_has_simulated_figures_before_and_after(doc):
    planes = [c["plane"] for c in doc["circle"]]
    assert planes == ["XY", "XZ", "YZ"]
    for c in doc["circle"]:
        sim = c["simulated"]
        for which in ("before", "after"):
            f = sim[which]
            assert f["roundness_um"] == pytest.approx(f["max_radial_um"] - f["min_radial_um"])
            assert len(f["quadrant_glitches"]) == 4
            assert f["glitch_max_um"] == max(g["height_um"] for g in f["quadrant_glitches"])


def test_the_figures_are_the_simulators_at_the_recommended_settings(doc):
    m = machine.load("mcu5x")
    c = next(c for c in doc["circle"] if c["plane"] == "XY")
    g = {a["axis"]: Gains(**a["after"]) for a in doc["axes"] if a["axis"] in "XY"}
    r = virtual_circle(m, "XY", g, radius_mm=10.0, feed_mm_min=6000.0, periods=1, seed=1)
    assert c["simulated"]["after"]["roundness_um"] == pytest.approx(r["roundness_um"], rel=1e-9)
    # the tuned machine draws a rounder circle than the one before, on the simulator as in the model
    assert c["simulated"]["after"]["roundness_um"] < c["simulated"]["before"]["roundness_um"]


def test_no_simulate_leaves_the_model_prediction_only():
    r = cli("machdr-cloud", "tune", "--machine", "mcu5x", "--no-verify", "--no-simulate", "--json")
    assert r.returncode == 0, r.stderr
    assert all("simulated" not in c for c in json.loads(r.stdout)["circle"])
