"""CLI contract of `machdr-cloud identify` and `tune`, on captures from the simulated TNC640."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from machdr.shared import machine

pytestmark = pytest.mark.slow

M = machine.load("mcu5x")
KEYS = {"axis", "kind", "params", "stderr", "fit_error", "coherence_mean", "resonance_hz",
        "damping_ratio", "bw_hz", "warnings"}


def cli(*args) -> subprocess.CompletedProcess:
    code = "from machdr.cloud.cli import main; main()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=120)


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """Velocity+position capture of X in one file, and of Z in two files (one loop each)."""
    from machdr.agent.capture import plan_capture, run
    from machdr.agent.config import AgentConfig
    from machdr.simulator.tnc640 import SimulatedTNC640
    out = tmp_path_factory.mktemp("caps")
    cfg, files = AgentConfig(), []
    with SimulatedTNC640(M, realism=True, seed=3) as sim:
        for axis, loops in (("X", [["velocity", "position"]]), ("Z", [["velocity"], ["position"]])):
            for lp in loops:
                plan = plan_capture(M, axis, lp, cfg, sim.read_gains(axis),
                                    sim.read_state(axis).position, duration_s=6.0)
                files.append(str(run(sim, plan, out).path))
    return files


@pytest.fixture(scope="module")
def models(captures, tmp_path_factory):
    r = cli("identify", *captures, "--machine", "mcu5x", "--json")
    assert r.returncode == 0, r.stderr
    path = tmp_path_factory.mktemp("models") / "models.json"
    path.write_text(r.stdout)
    return json.loads(r.stdout), path


def test_identify_json_contract(models):
    docs, _ = models
    assert [d["axis"] for d in docs] == ["X", "Z"]
    for d in docs:
        assert KEYS <= set(d)
        assert set(d["params"]) == {"jm", "bm", "mt", "ct", "k"}
        assert d["kind"] == "linear" and d["fit_error"] < 0.05
        p, r2 = M.axes[d["axis"]].plant, M.axes[d["axis"]].r_m_rad ** 2
        assert d["effective"]["jm"] == pytest.approx(p.jm + p.mt * r2, rel=0.02)
        assert d["resonance_hz"] > 50


def test_identify_with_mass_gives_absolute_table(captures):
    r = cli("identify", captures[0], "--mass-kg", "X=250.8211", "--json")
    assert r.returncode == 0, r.stderr
    (d,) = json.loads(r.stdout)
    assert d["params"]["mt"] == pytest.approx(250.8211)
    assert d["params"]["k"] == pytest.approx(M.axes["X"].plant.k, rel=0.03)


def test_tune_json_contract(models):
    _, path = models
    r = cli("tune", "--machine", "mcu5x", "--models", str(path), "--method", "auto", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["machine"] == "mcu5x"
    assert doc["groups"][0]["axes"] == ["X", "Z"] and doc["groups"][0]["bw_hz"] > 0
    for a in doc["axes"]:
        assert {"axis", "before", "after", "predicted", "binding", "infeasible"} <= set(a)
        # the full structure adds the feedforward it designed (and filters where it set any)
        assert {"kpp", "kvp", "kvi", "vel_ff", "acc_ff", "vis_ff"} <= set(a["after"])
        assert set(a["after"]) <= {"kpp", "kvp", "kvi", "vel_ff", "acc_ff", "vis_ff", "coulomb_ff",
                                   "ff_time_s", "filters"}
        for loop in ("velocity", "position"):
            assert {"gm_db", "pm_deg", "peak_db", "bw_hz"} <= set(a["predicted"][loop])
        assert {"peak_db", "bw_hz", "circle_radial_um", "following_um"} <= set(a["predicted"]["tracking"])
    r = cli("tune", "--machine", "mcu5x", "--models", str(path), "--structure", "p-pi", "--json")
    for a in json.loads(r.stdout)["axes"]:   # the paper's design: three gains, nothing else
        assert set(a["after"]) == {"kpp", "kvp", "kvi"}


def test_tune_machine_plant_tables_and_methods():
    r = cli("tune", "--machine", "mcu5x", "--method", "two-step", "--no-verify")
    assert r.returncode == 0, r.stderr
    assert "common position bandwidth" in r.stdout and "infeasible vel_peak_db" in r.stdout


def test_tune_text_shows_the_worst_case_and_the_price_of_robustness(tmp_path):
    """Y's screw ±30 % stiff over its travel and a 0-250 kg payload: the text names the worst
    position GM and its case, and the bandwidth the robustness cost; X (no k_at) shows neither."""
    from pathlib import Path
    text = (Path(__file__).resolve().parents[2] / "shared" / "machines" / "mcu5x.toml").read_text()
    y = M.axes["Y"].plant.k
    head, sep, tail = text.partition("[axes.Y.plant]\n")
    text = head + sep + (f"k_at = [[-300.0, {0.7 * y!r}], [0.0, {y!r}], [300.0, {1.3 * y!r}]]\n"
                         "mt_payload_kg = [0.0, 250.0]\n") + tail
    assert "k_at" in text
    (tmp_path / "varied.toml").write_text(text)
    r = cli("tune", "--machine", str(tmp_path / "varied.toml"), "--structure", "p-pi", "--no-verify",
            "--no-simulate", "--json")
    assert r.returncode == 0, r.stderr
    ys = {a["axis"]: a for a in json.loads(r.stdout)["axes"]}
    w, price = ys["Y"]["predicted"]["worst"], ys["Y"]["robustness"]
    r = cli("tune", "--machine", str(tmp_path / "varied.toml"), "--structure", "p-pi", "--no-verify",
            "--no-simulate")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    at = next(i for i, ln in enumerate(lines) if ln.startswith("Y    after"))
    block = "\n".join(lines[at:at + 4])
    assert f"worst of {w['cases']} cases:" in block and f"GMp {w['position']['gm_db']:.2f}" in block
    assert f"(GMp at {w['case']['position.gm_db']})" in block
    assert f"alone {price['nominal_bw_hz']:.2f} Hz on the nominal plant" in block
    assert sum("price of robustness" in ln for ln in lines) == 1      # Y only


@pytest.mark.parametrize("args,msg", [
    (["identify", "/nonexistent.mcap"], "no such capture file"),
    (["tune", "--models", "/nonexistent.json"], "not found"),
    (["identify", "/etc/hostname"], "capture"),
    (["tune", "--machine", "nosuch"], "not found"),
    (["identify", "x.mcap", "--mass-kg", "X=heavy"], "AXIS=KG"),
    (["identify", "/tmp"], "/tmp is a folder, not a capture file"),
    (["demo", "--duration-s", "nan"], "'nan' is not a number"),
    (["demo", "--duration-s", "0.5"], "0.5 is below the minimum 1"),
    (["monitor", "--duration-s", "nan"], "'nan' is not a number"),
])
def test_bad_input_is_one_line_with_a_hint(args, msg):
    r = cli(*args)
    assert r.returncode == (2 if "--duration-s" in args else 1), r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0] and "hint:" in lines[0], r.stderr


def test_models_file_that_is_not_models(tmp_path):
    p = tmp_path / "m.json"
    p.write_text(json.dumps({"axis": "X"}))
    r = cli("tune", "--models", str(p))
    assert r.returncode == 1 and "list of axis models" in r.stderr


@pytest.mark.parametrize("change,msg", [
    (lambda d: d[0]["params"].update(jm=-1.0), "params.jm = -1.0"),
    (lambda d: d[0]["params"].update(k="abc"), "params.k = 'abc'"),
    (lambda d: d[0]["params"].update(ct=float("nan")), "params.ct = nan"),
    (lambda d: d[0].pop("params"), "no params table"),
    (lambda d: d.clear(), "non-empty list"),
])
def test_a_models_file_with_bad_numbers_is_refused_naming_them(models, tmp_path, change, msg):
    docs = json.loads(json.dumps(models[0]))
    change(docs)
    p = tmp_path / "m.json"
    p.write_text(json.dumps(docs))
    r = cli("tune", "--models", str(p), "--json")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and r.stdout == "" and len(lines) == 1 and msg in lines[0], r.stderr


def test_captures_of_an_axis_the_machine_file_lacks_are_refused(captures, tmp_path):
    from importlib import resources
    text = resources.files("machdr.shared.machines").joinpath("mcu5x.toml").read_text()
    cut = text[:text.index("[axes.X]")] + text[text.index("[axes.Y]"):]
    cut = cut.replace('sync_groups = [["X", "Y", "Z", "A", "C"]]', 'sync_groups = [["Y", "Z", "A", "C"]]')
    m = tmp_path / "m.toml"
    m.write_text(cut)
    r = cli("identify", captures[0], "--machine", str(m), "--json")
    assert r.returncode == 1 and "axis X" in r.stderr and r.stdout == "", r.stderr


def test_identify_a_folder_hints_at_its_files(tmp_path):
    r = cli("identify", str(tmp_path))
    assert r.returncode == 1 and f"hint: pass the capture files in it, e.g. {tmp_path}/*.mcap" in r.stderr


@pytest.fixture(scope="module")
def history_dir(tmp_path_factory):
    from machdr.cloud.store import Store
    d = tmp_path_factory.mktemp("hist")
    s = Store(d / "history.db")
    s.seen("mcu5x")
    s.seen("m2")
    s.close()
    return d


@pytest.mark.parametrize("args,msg", [
    (["history", "nosuch"], "no machine 'nosuch' in the history (hint: known machines: m2, mcu5x"),
    (["history", "BAD ID!"], "machine id 'BAD ID!' cannot be used in a Zenoh key (hint: use letters"),
    (["history", "a/b"], "machine id 'a/b' cannot be used"),
])
def test_history_of_an_unknown_or_malformed_machine_is_an_error(history_dir, args, msg):
    r = cli(*args, "--data-dir", str(history_dir))
    assert r.returncode == 1 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], r.stderr


def test_history_of_a_known_machine_without_events_is_empty(history_dir):
    r = cli("history", "m2", "--data-dir", str(history_dir), "--json")
    assert r.returncode == 0 and json.loads(r.stdout) == [], r.stderr
