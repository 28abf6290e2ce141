"""Helpers for the capture tests: synthetic recordings and small capture files (no simulator)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from machdr.shared.capturefile import CaptureWriter
from machdr.shared.driver import Recording
from machdr.shared.gains import Gains
from machdr.shared.messages import SIGNALS, CaptureMeta, Excitation

FS = 1000.0


def recording(loop: str = "velocity", n: int = 2500, seed: int = 0) -> Recording:
    rng = np.random.default_rng(seed)
    arrays = {s: rng.standard_normal(n) for s in SIGNALS}
    return Recording(axis="Y", loop=loop, sample_rate_hz=FS, **arrays)


def meta(capture_id: str = "m1-Y-test-000001", loops=("velocity", "position")) -> CaptureMeta:
    exc = {lp: Excitation(loop=lp, f0_hz=1, f1_hz=200, duration_s=2.5, amplitude=1.0,
                          amplitude_unit="rad/s", fade_s=0.1, periods=1) for lp in loops}
    return CaptureMeta(capture_id=capture_id, machine_id="m1", axis="Y", axis_kind="linear",
                       loops=list(loops), gains=Gains(kpp=30, kvp=10, kvi=1000), driver="test",
                       sample_rate_hz=FS, block_size=1000, excitation=exc,
                       software_version="test", created_utc="2026-12-13T00:00:00Z")


def block_slices(rec: Recording, block: int):
    for a in range(0, len(rec), block):
        yield Recording(axis=rec.axis, loop=rec.loop, sample_rate_hz=rec.sample_rate_hz,
                        **{s: getattr(rec, s)[a:a + block] for s in SIGNALS})


def write(path: Path, recs: list[Recording], *, aborted: bool = False, reason: str = "",
          block: int = 1000, **kw) -> Path:
    w = CaptureWriter(path, meta(loops=[r.loop for r in recs]), **kw)
    for r in recs:
        for b in block_slices(r, block):
            w.add_block(b)
        w.end_loop(r.loop, aborted, reason)
    return w.finish(aborted, reason)
