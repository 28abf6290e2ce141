"""machdr-agent CLI: --json contract, dry run, one-line errors, inspect, SIGKILL mid-capture."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from machdr.agent import config
from machdr.agent.cli import main
from machdr.shared import capturefile
from tests.testkit import run_main

ROOT = Path(__file__).resolve().parents[2]
AGENT = [sys.executable, "-c", "from machdr.agent.cli import main; main()"]


def run(capsys, *argv) -> tuple[int, str, str]:
    return run_main(main, capsys, *argv)



def test_json_contract(capsys, tmp_path):
    rc, out, _ = run(capsys, "capture", "-a", "z", "--loop", "position", "--duration-s", "1",
                     "--out", str(tmp_path), "--json")
    doc = json.loads(out)
    assert rc == 0 and {"capture_id", "files", "published", "aborted"} <= set(doc)
    assert doc["published"] is False and doc["aborted"] is False
    assert Path(doc["files"][0]).parent == tmp_path.resolve()
    cap = capturefile.read(doc["files"][0])
    assert cap.meta.capture_id == doc["capture_id"] and list(cap.recordings) == ["position"]


def test_text_output_and_aborted_exit_code(capsys, tmp_path):
    cfg = tmp_path / "agent.toml"
    cfg.write_text("[limits]\ncurrent_fraction = 0.1\n")
    rc, out, err = run(capsys, "capture", "-a", "Y", "--duration-s", "1", "--out", str(tmp_path),
                       "--config", str(cfg))
    last = err.strip().splitlines()[-1]  # earlier stderr lines are the progress bar
    assert rc == 1 and last.startswith("machdr-agent: capture aborted: current") and "hint:" in last
    assert ".mcap" in out and "not published" in out
    assert capturefile.read(next(tmp_path.glob("*.mcap"))).meta.aborted


def test_dry_run_moves_nothing(capsys, tmp_path):
    rc, out, _ = run(capsys, "capture", "-a", "X", "--dry-run", "--json", "--out", str(tmp_path))
    doc = json.loads(out)
    assert rc == 0 and doc["safe"] and set(doc["loops"]) == {"velocity", "position"}
    v = doc["loops"]["velocity"]
    limit = doc["current_limit_a"]  # auto amplitude: at most 25 % of the limit predicted
    assert 0 < v["peak_current_a"] <= 0.251 * limit
    st = doc["steady"]       # the constant-speed segments, before the chirps
    assert v["duration_s"] == 10 and doc["duration_s"] == pytest.approx(20 + st["duration_s"])
    assert 0 < st["duration_s"] <= 1.5 and 0 < st["peak_current_a"] <= 0.401 * limit
    assert v["excitation"]["amplitude_source"] == "auto" and v["excitation"]["f1_hz"] == 2000
    assert list(tmp_path.iterdir()) == []
    rc, out, _ = run(capsys, "capture", "-a", "X", "--dry-run")
    assert rc == 0 and "envelope: ok" in out


@pytest.mark.parametrize("argv, needle", [
    (["capture", "-a", "W"], "has no axis 'W'"),
    (["capture", "-a", "Y", "--machine", "nope.toml"], "machine file 'nope.toml' not found"),
    (["capture", "-a", "Y", "--loop", "speed"], "'speed' is not one of"),
    (["inspect", "missing.mcap"], "no such capture file"),
    (["inspect", "."], "is a folder, not a capture file"),
    (["upload"], "no Zenoh endpoint"),
    (["capture", "-a", "Y", "--duration-s", "nan", "--no-publish"], "'nan' is not a number"),
    (["capture", "-a", "Y", "--duration-s", "inf", "--no-publish"], "inf is not a finite number"),
    (["capture", "-a", "Y", "--duration-s", "fast", "--no-publish"], "'fast' is not a number"),
    (["capture", "-a", "Y", "--duration-s", "700", "--no-publish"], "700 is above the maximum 600"),
])
def test_bad_input_is_one_line(capsys, argv, needle):
    rc, _, err = run(capsys, *argv)
    assert rc in (1, 2) and needle in err
    assert len(err.strip().splitlines()) == 1 and "hint:" in err


def test_config_errors_name_file_key_value(capsys, tmp_path):
    bad = tmp_path / "agent.toml"
    bad.write_text('[zenoh]\nconect = ["tcp/127.0.0.1:7447"]\n')
    rc, _, err = run(capsys, "capture", "-a", "Y", "--config", str(bad))
    assert rc == 1 and f"{bad}: zenoh.conect" in err and "hint:" in err
    bad.write_text("[limits]\ncurrent_fraction = 1.5\n")
    rc, _, err = run(capsys, "capture", "-a", "Y", "--config", str(bad))
    assert "limits.current_fraction = 1.5" in err and len(err.strip().splitlines()) == 1


def test_deploy_example_is_valid_and_documents_every_key():
    cfg = config.load(ROOT / "deploy" / "agent.toml")
    # secure as shipped: TLS role file, signatures required, absolute state paths
    assert cfg.agent.machine_id == "mcu5x" and cfg.zenoh.role_file == "agent" and not cfg.zenoh.connect
    assert cfg.security.require_signature and not cfg.zenoh.allow_insecure
    assert all(Path(p).is_absolute() for p in (cfg.agent.out_dir, cfg.agent.spool_dir, cfg.daemon.state_dir))
    text = (ROOT / "deploy" / "agent.toml").read_text()
    for section, model in [("agent", config.AgentSection), ("zenoh", config.AgentZenoh),
                           ("upload", config.UploadSection), ("limits", config.SafetyLimits),
                           ("daemon", config.DaemonSection), ("security", config.SecuritySection),
                           ("sim", config.SimSection)]:
        for key in model.model_fields:
            assert key in text, f"[{section}] {key} missing from deploy/agent.toml"
    for key in config.AgentZenoh.model_fields["max_payload_bytes"].annotation.model_fields:
        assert f"\n{key} = " in text, f"[zenoh.max_payload_bytes] {key} missing from deploy/agent.toml"


def test_inspect_reports_and_recovers(capsys, tmp_path):
    rc, out, _ = run(capsys, "capture", "-a", "C", "--loop", "velocity", "--duration-s", "1",
                     "--out", str(tmp_path), "--json")
    path = Path(json.loads(out)["files"][0])
    rc, out, _ = run(capsys, "inspect", str(path), "--json")
    doc = json.loads(out)
    assert rc == 0 and doc["loops"]["velocity"]["samples"] == 10000
    assert doc["steady"]["samples"] > 0 and not doc["steady"]["aborted"]   # the segments after it
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 4])   # inside the chirp
    rc, _, err = run(capsys, "inspect", str(cut))
    assert rc == 1 and "--recover" in err
    rc, out, _ = run(capsys, "inspect", str(cut), "--recover", "--json")
    doc = json.loads(out)
    assert rc == 0 and doc["recovered"] and 0 < doc["loops"]["velocity"]["samples"] < 10000


@pytest.mark.slow
def test_sigkill_mid_capture_leaves_a_recoverable_or_rejected_file(tmp_path):
    out = tmp_path / "out"
    argv = AGENT + ["capture", "-a", "Y", "--loop", "velocity", "--duration-s", "40",
                    "--seed", "7", "--out", str(out), "--json"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            parts = list(out.glob("*.part")) if out.exists() else []
            if parts and parts[0].stat().st_size > 300_000:
                break
            time.sleep(0.02)
        else:
            pytest.fail("capture did not start writing")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not list(out.glob("*.mcap")), "an interrupted capture must not look complete"
    part = next(out.glob("*.part"))
    with pytest.raises(capturefile.CaptureFileError):
        capturefile.read(part)
    cap = capturefile.read(part, recover=True)
    rec = cap.recordings["velocity"]
    assert cap.recovered and rec.aborted and 0 < len(rec) < 400_000
    # the recovered samples are exactly those of the same (seeded) capture run to the end
    from machdr.agent import drivers
    from machdr.shared import machine
    m = machine.load("mcu5x")
    with drivers.open_driver("sim", m, config.default(), seed=7) as d:
        ref = d.excite("Y", "velocity", _chirp_of(cap), block=1000)
    np.testing.assert_array_equal(rec.position, ref.position[:len(rec)])


def _chirp_of(cap):
    from machdr.shared.chirp import Chirp, log_chirp
    e = cap.meta.excitation["velocity"]
    return log_chirp(Chirp(e.f0_hz, e.f1_hz, e.duration_s, e.amplitude, e.fade_s, e.periods),
                     cap.meta.sample_rate_hz)
