"""`make demo` as a test: the whole flow on a shortened excitation, real processes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent


def test_demo_runs_the_whole_flow_and_leaves_everything_in_one_folder(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([str(BIN / "machdr-cloud"), "demo", "--out", str(out), "--duration-s", "3",
                        "--json"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["exit_codes"] == {"agent": 0, "cloud": 0}          # every process stopped cleanly
    assert set(s["axes"]) == {"X", "Y", "Z", "A", "C"}
    bw = s["groups"][0]["bw_hz"]
    for v in s["axes"].values():
        assert v["identified"]["jm"] > 0
        assert abs(v["predicted"]["position"]["bw_hz"] - bw) / bw < 0.02   # synchronised
        assert v["after"] != v["before"]                                   # applied on the machine
    assert "matches prediction" in s["verification"]
    assert [c["plane"] for c in s["circle"]] == ["XY", "XZ", "YZ"]
    report = Path(s["report"])
    assert report.is_file() and report.parent.parent == out
    assert list((out / "captures").glob("*.mcap")) and (out / "cloud-data" / "history.db").is_file()
    assert (out / "summary.json").is_file()
    # every axis's verification capture reached the cloud before it was stopped
    from machdr.cloud.store import Store
    st = Store(out / "cloud-data" / "history.db")
    try:
        verified = {c["axis"] for c in st.captures("mcu5x") if c["loops"] == ["position"]
                    and c["meta"]["gains"] == s["axes"][c["axis"]]["after"]}
    finally:
        st.close()
    assert verified == set(s["axes"]), verified
    assert "no verification capture" not in report.read_text()
    assert not list((out / "spool" / "pending").glob("*.mcap"))


def test_the_demo_says_what_the_cloud_did_not_acknowledge_in_time(tmp_path):
    """The wait before stopping the cloud is bounded: one line naming what is left."""
    import pytest

    from machdr.agent.audit import AuditLog
    from machdr.cloud.demo import DemoError, _drain
    (tmp_path / "spool" / "pending").mkdir(parents=True)
    (tmp_path / "spool" / "pending" / "mcu5x-Y-20261217T000000Z-abcdef.mcap").write_bytes(b"x")
    log = AuditLog(tmp_path / "state" / "audit.db", "mcu5x")
    log.append("verified", reason="measured matches prediction")
    log.close()
    with pytest.raises(DemoError) as ei:
        _drain(tmp_path, tmp_path / "state", "mcu5x", 0.5)
    line = ei.value.oneline()
    assert "timed out after 0.5 s" in line and "mcu5x-Y-20261217T000000Z-abcdef" in line
    assert "1 audit entry" in line and "hint:" in line and "\n" not in line
