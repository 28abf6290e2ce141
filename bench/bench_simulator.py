"""Simulator speed: real-time factor of a 20 s, 10 kHz chirp per mcu5x axis, realism on."""

from __future__ import annotations

import math
import time

import numpy as np

from machdr.shared import machine
from machdr.shared.chirp import Chirp, log_chirp
from machdr.simulator import engine

TARGET = 100.0           # × faster than real time, one core
BLOCK = 1000             # as the driver runs it: block by block, state carried
PY_SPAN_S = 0.5          # the plain-Python baseline runs this long, then is extrapolated


def _run_blocks(plant, s, axis, cmd, seed: int) -> float:
    """Wall time of the whole command through the numba engine, block by block."""
    state, rng, lim = engine.initial_state(plant), np.random.default_rng(seed), engine.limits(axis)
    t0 = time.perf_counter()
    for i in range(0, cmd.size, BLOCK):
        b = engine.run(plant, s, axis.gains, lim, state, "velocity", cmd[i:i + BLOCK], rng)
        if b.status != engine.OK:
            raise RuntimeError(f"trip during the benchmark: {engine.STATUS_TEXT[b.status]}")
    return time.perf_counter() - t0


def _python_loop(plant, s, gains, lim, cmd, nz) -> None:
    """The engine's per-sample loop in plain Python (same arithmetic, numpy matrix-vector)."""
    z, ubuf, integ = np.zeros(plant.phi.shape[0]), np.zeros(plant.delay_samples + 2), 0.0
    q = lambda v, r: v if r <= 0 else r * round(v / r)  # noqa: E731
    for k in range(cmd.size):
        speed = q(z[1] + nz[1, k], s.speed_quant_rad_s)
        q(z[plant.pos_index] + nz[0, k], s.pos_quant)
        e = cmd[k] - speed
        trial = integ + gains.kvi * plant.ts_s * e
        u = gains.kvp * e + trial
        if abs(u) > lim.current_a:
            u, trial = math.copysign(lim.current_a, u), (integ if u * e > 0 else trial)
        integ = trial
        ubuf[:-1], ubuf[-1] = ubuf[1:], u
        f = -s.friction * math.tanh(z[plant.friction_index] / s.v_eps)
        z = plant.phi @ z + plant.gamma_a * ubuf[0] + plant.gamma_b * ubuf[1] + plant.gamma_f * f


def main() -> bool:
    m = machine.load("mcu5x")
    fs = m.machine.sample_rate_hz
    chirp = Chirp(f0_hz=1.0, f1_hz=1000.0, duration_s=20.0, amplitude=2.0)
    cmd = log_chirp(chirp, fs)
    ts = 1.0 / fs

    first = m.axes["X"]
    p0 = engine.discretise(first, ts)
    t0 = time.perf_counter()
    engine.run(p0, engine.sensors(first, ts), first.gains, engine.limits(first),
               engine.initial_state(p0), "velocity", cmd[:10], np.random.default_rng(0))
    print(f"first call (numba compile or cache load): {time.perf_counter() - t0:.2f} s")

    worst = math.inf
    print(f"{'axis':4} {'sim s':>8} {'wall s':>8} {'x real time':>12}")
    for name, axis in m.axes.items():
        plant, s = engine.discretise(axis, ts), engine.sensors(axis, ts)
        wall = _run_blocks(plant, s, axis, cmd, seed=1)
        factor = chirp.duration_s / wall
        worst = min(worst, factor)
        print(f"{name:4} {chirp.duration_s:8.1f} {wall:8.3f} {factor:12.0f}")

    n_py = int(PY_SPAN_S * fs)
    s = engine.sensors(first, ts)
    nz = engine.noise(np.random.default_rng(1), s, n_py)
    t0 = time.perf_counter()
    _python_loop(p0, s, first.gains, engine.limits(first), cmd[:n_py], nz)
    py_factor = PY_SPAN_S / (time.perf_counter() - t0)
    print(f"baseline, plain Python loop on X ({PY_SPAN_S} s, extrapolated): "
          f"{py_factor:.2f}x real time, so 20 s take {chirp.duration_s / py_factor:.0f} s")
    print(f"slowest axis {worst:.0f}x real time (target >= {TARGET:.0f}x), "
          f"{worst / py_factor:.0f}x the baseline")
    return worst >= TARGET


if __name__ == "__main__":
    raise SystemExit(0 if main() else 1)
