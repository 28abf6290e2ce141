"""Capture file size and write throughput for a 20 s, 10 kHz capture (one loop, 200k samples).

Compares, in the same run and on the same simulated recording: the capture format (1000-sample
JSON blocks, zstd, a chunk per block, 1 kHz plot channel), the same without compression, and a
baseline with one message per sample. Target: the block format writes at least 5x more samples/s
than one message per sample and the zstd file is at most half the uncompressed one.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from mcap.writer import CompressionType

from machdr.shared import capturefile, machine
from machdr.shared.driver import Recording
from machdr.shared.messages import SIGNALS

DURATION_S, BLOCK = 20.0, 1000


def recording() -> tuple[Recording, float]:
    """A 20 s velocity-loop capture of mcu5x Y from the simulator, and the time it took."""
    from machdr.agent import capture, config, drivers
    m = machine.load("mcu5x")
    cfg = config.default()
    with drivers.open_driver("sim", m, cfg, seed=0) as d:
        plan = capture.plan_capture(m, "Y", ["velocity"], cfg, d.read_gains("Y"),
                                    d.read_state("Y").position, duration_s=DURATION_S)
        from machdr.shared.chirp import log_chirp
        t0 = time.perf_counter()
        rec = d.excite("Y", "velocity", log_chirp(plan.loops[0].chirp, plan.sample_rate_hz))
        return rec, time.perf_counter() - t0


def write(path: Path, rec: Recording, block: int, **kw) -> float:
    from machdr.agent.capture import _slice
    meta = _meta(rec, block)
    t0 = time.perf_counter()
    w = capturefile.CaptureWriter(path, meta, **kw)
    for a in range(0, len(rec), block):
        w.add_block(_slice(rec, a, min(a + block, len(rec))))
    w.end_loop(rec.loop, False)
    w.finish(False)
    return time.perf_counter() - t0


def _meta(rec: Recording, block: int):
    from machdr.shared.gains import Gains
    from machdr.shared.messages import CaptureMeta, Excitation
    return CaptureMeta(capture_id="bench-Y-1", machine_id="bench", axis="Y", axis_kind="linear",
                       loops=["velocity"], gains=Gains(kpp=32, kvp=10, kvi=1000), driver="bench",
                       sample_rate_hz=rec.sample_rate_hz, block_size=block,
                       excitation={"velocity": Excitation(
                           loop="velocity", f0_hz=1, f1_hz=2000, duration_s=DURATION_S,
                           amplitude=0.8, amplitude_unit="rad/s", fade_s=0.1, periods=1)},
                       software_version="bench", created_utc="2026-01-01T00:00:00Z")


def main() -> bool:
    rec, sim_s = recording()
    n = len(rec)
    print(f"recording: {n} samples x {len(SIGNALS)} signals ({DURATION_S:g} s at "
          f"{rec.sample_rate_hz:g} Hz), simulated in {sim_s:.2f} s")
    cases = {
        "blocks, zstd (capture format)": dict(block=BLOCK),
        "blocks, zstd, no plot channel": dict(block=BLOCK, plot_rate_hz=0),
        "blocks, uncompressed": dict(block=BLOCK, compression=CompressionType.NONE),
        "one message per sample (baseline)": dict(block=1, plot_rate_hz=0, flush_blocks=False),
    }
    res = {}
    with tempfile.TemporaryDirectory() as d:
        for name, kw in cases.items():
            p = Path(d) / f"{len(res)}.mcap"
            block = kw.pop("block")
            secs = write(p, rec, block, **kw)
            t0 = time.perf_counter()
            cap = capturefile.read(p)
            read_s = time.perf_counter() - t0
            assert len(cap.recordings["velocity"]) == n
            res[name] = (p.stat().st_size, secs, read_s)
            print(f"  {name:36} {p.stat().st_size / 1e6:7.2f} MB  write {secs:6.2f} s "
                  f"({n / secs / 1e3:8.0f} k samples/s)  read {read_s:5.2f} s")
    fmt, raw, base = (res["blocks, zstd (capture format)"], res["blocks, uncompressed"],
                      res["one message per sample (baseline)"])
    speedup = base[1] / fmt[1]
    ratio = fmt[0] / raw[0]
    print(f"capture format vs one message per sample: {speedup:.1f}x faster, "
          f"{base[0] / fmt[0]:.1f}x smaller; zstd/uncompressed size {ratio:.2f}")
    return speedup >= 5 and ratio <= 0.5


if __name__ == "__main__":
    raise SystemExit(0 if main() else 1)
