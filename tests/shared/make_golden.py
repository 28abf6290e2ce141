"""Make a golden capture file and the JSON of what it decodes to (tests/data/golden/).

    python -m tests.shared.make_golden capture-v1      # from the checkout's root

The capture is a real one: ``machdr-agent capture`` on the simulated MCU-5X (axis Y, both loops,
simulator seed 1, 0.1 s chirps at 10 kHz in 500-sample blocks), about 80 kB. A golden file is
made once and never rewritten: when the format changes on purpose, make a new one beside the old
(``capture-v2``), so the test keeps proving that files written by earlier versions still read.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from machdr.shared import capturefile
from machdr.shared.messages import SIGNALS

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden"
EDGE = 5   # samples kept verbatim at each end of each signal

AGENT_TOML = """\
[agent]
machine = "mcu5x"
driver = "sim"
out_dir = "out"
spool_dir = "spool"

[excitation]
block = 500
plot_rate_hz = 500.0

[excitation.velocity]
f0_hz = 20.0
duration_s = 0.1
fade_s = 0.02

[excitation.position]
f0_hz = 20.0
duration_s = 0.1
fade_s = 0.02

[sim]
seed = 1

[daemon]
state_dir = "state"
"""


def _sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.asarray(a, dtype="<f8").tobytes()).hexdigest()


def decoded(path: Path) -> dict:
    """What ``capturefile.read`` makes of ``path``, as plain JSON data (samples at the ends of
    each signal verbatim, every signal's sha256)."""
    cap = capturefile.read(path)
    recordings = {}
    for loop, rec in cap.recordings.items():
        arrays = {s: np.asarray(getattr(rec, s), dtype=float) for s in SIGNALS}
        recordings[loop] = {
            "n_samples": len(rec), "sample_rate_hz": rec.sample_rate_hz, "aborted": rec.aborted,
            "reason": rec.reason, "t0_ns": rec.extra["t0_ns"],
            "digest": capturefile.digest(arrays),
            "sha256": {s: _sha256(a) for s, a in arrays.items()},
            "first": {s: a[:EDGE].tolist() for s, a in arrays.items()},
            "last": {s: a[-EDGE:].tolist() for s, a in arrays.items()},
        }
    return {"recovered": cap.recovered, "meta": cap.meta.model_dump(mode="json"),
            "end": cap.end.model_dump(mode="json") if cap.end else None, "recordings": recordings}


def layout(path: Path) -> dict:
    """What a generic MCAP tool sees (the ``mcap`` library): profile, channels, metadata."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        schemas = {i: s.name for i, s in summary.schemas.items()}
        counts = summary.statistics.channel_message_counts
        return {
            "profile": reader.get_header().profile,
            "channels": {c.topic: {"schema": schemas[c.schema_id], "encoding": c.message_encoding,
                                   "messages": counts[c.id]} for c in summary.channels.values()},
            "metadata": sorted(m.name for m in reader.iter_metadata()),
        }


def file_facts(path: Path) -> dict:
    return {"name": path.name, "size_bytes": path.stat().st_size,
            "sha256": capturefile.sha256_file(path)}


def make(name: str) -> Path:
    mcap, expected = GOLDEN / f"{name}.mcap", GOLDEN / f"{name}.json"
    if mcap.exists() or expected.exists():
        sys.exit(f"{mcap} exists: golden files are never rewritten; give a new name")
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "agent.toml").write_text(AGENT_TOML)
        agent = Path(sys.executable).parent / "machdr-agent"
        r = subprocess.run([str(agent), "capture", "--config", "agent.toml", "--axis", "Y",
                            "--no-publish", "--json"], cwd=d, capture_output=True, text=True,
                           check=True)
        (made,) = json.loads(r.stdout)["files"]
        GOLDEN.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(made, mcap)
    doc = {"made_by": f"python -m tests.shared.make_golden {name}", "file": file_facts(mcap),
           "decoded": decoded(mcap), "mcap": layout(mcap)}
    expected.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return mcap


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    print(make(sys.argv[1]))
