"""`make demo` as a test: the whole flow on a shortened excitation, real processes."""

import json
import subprocess
import sys
from pathlib import Path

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
    for a, v in s["axes"].items():
        assert v["identified"]["jm"] > 0
        assert abs(v["predicted"]["position"]["bw_hz"] - bw) / bw < 0.02   # synchronised
        assert v["after"] != v["before"]                                   # applied on the machine
    assert "matches prediction" in s["verification"]
    assert [c["plane"] for c in s["circle"]] == ["XY", "XZ", "YZ"]
    report = Path(s["report"])
    assert report.is_file() and report.parent.parent == out
    assert list((out / "captures").glob("*.mcap")) and (out / "cloud-data" / "history.db").is_file()
    assert (out / "summary.json").is_file()
