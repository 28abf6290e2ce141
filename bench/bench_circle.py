"""Circle test run time: `machdr-sim circle` (realism on) on the MCU-5X at ISO 230-4 style radii
and feeds, wall time against the simulated time of each axis (transient + the evaluated revolution)."""

from __future__ import annotations

import time

from machdr.shared import circle as circ
from machdr.shared import machine
from machdr.simulator import trajectory
from machdr.simulator.cli import virtual_circle

CASES = [("XY", 10.0, 500.0), ("XY", 10.0, 6000.0), ("XZ", 100.0, 2000.0)]   # plane, mm, mm/min
TARGET = 20.0        # × faster than real time, the slowest case


def main() -> bool:
    m = machine.load("mcu5x")
    fs = m.machine.sample_rate_hz
    virtual_circle(m, "XY", radius_mm=1.0, freq_hz=8.0, periods=1)   # numba compile / cache load
    worst = float("inf")
    print(f"{'plane':5} {'R mm':>6} {'mm/min':>7} {'sim s':>7} {'wall s':>7} {'x real time':>12} "
          f"{'roundness um':>13}")
    for plane, r_mm, feed in CASES:
        f = circ.freq_hz(r_mm * 1e-3, feed / 60e3)
        names = trajectory.linear_axes(m, plane, 2)
        settle = max(trajectory.settle_time_s(m.axes[a], m.axes[a].gains) for a in names)
        n, _ = trajectory.samples(settle, f, 1, fs)
        t0 = time.perf_counter()
        d = virtual_circle(m, plane, radius_mm=r_mm, feed_mm_min=feed, periods=1, seed=1)
        wall = time.perf_counter() - t0
        factor = n / fs / wall
        worst = min(worst, factor)
        print(f"{plane:5} {r_mm:6g} {feed:7g} {n / fs:7.1f} {wall:7.2f} {factor:12.0f} "
              f"{d['roundness_um']:13.2f}")
    print(f"slowest case {worst:.0f}x real time (target >= {TARGET:.0f}x)")
    return worst >= TARGET


if __name__ == "__main__":
    raise SystemExit(0 if main() else 1)
