"""Repeatability (issue 18): five capture sets of every axis of the simulated MCU-5X, each with
its own noise seed, each identified and tuned (structure full) as the cloud does. Printed: the
spread of every identified parameter and of every recommended setting over the five, against the
issue's targets (the gains Kpp, Kvp, Kvi <= 1 %, table mode <= 0.5 %; the feedforward's spread is
reported: it follows the friction and damping estimates, the least repeatable of the parameters;
the smoothing ff_time_s as its range in µs, since it is often about 0).
Spread = (max - min) / mean; 1-sigma relative beside it."""

from __future__ import annotations

import tempfile
import time

import numpy as np

from machdr.agent.capture import AxisCapture
from machdr.agent.config import AgentConfig
from machdr.cloud import engine
from machdr.shared import machine
from machdr.shared.gains import FF_NAMES, GAIN_NAMES
from machdr.simulator.tnc640 import SimulatedTNC640

SETS = 5
GAINS_SPREAD, MODE_SPREAD = 0.01, 0.005     # the targets
DURATION_S = 10.0                           # the default chirp per loop


def capture_set(m, seed: int, out) -> list:
    """One capture of both loops of every axis, each on a fresh control (the same machine)."""
    caps = []
    for name in m.axes:
        with SimulatedTNC640(m, realism=True, seed=seed) as sim:
            res = AxisCapture(m, name, ["velocity", "position"], AgentConfig(),
                              duration_s=DURATION_S).run(sim, out)
        caps.append(res.written.capture)
    return caps


def spread(values) -> tuple[float, float]:
    v = np.asarray(values, float)
    mean = float(np.mean(v))
    if mean == 0:
        return 0.0, 0.0
    return float(np.ptp(v) / abs(mean)), float(np.std(v, ddof=1) / abs(mean))


def main() -> bool:
    m = machine.load("mcu5x")
    idents, designs = [], []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        for seed in range(1, SETS + 1):
            ids = engine.identify_captures(m, capture_set(m, seed, d))
            idents.append({i.axis: i for i in ids})
            designs.append({a.axis: a.after for a in
                            engine.tune_machine(m, ids, verify=False, circle=False, structure="full").axes})
    print(f"{SETS} capture sets of {len(m.axes)} axes, identified and tuned in {time.perf_counter() - t0:.1f} s")
    ok = True
    print(f"\n{'axis':4} {'quantity':12} {'spread %':>9} {'1-sigma %':>9}  target")
    for a in m.axes:
        rows = [("Je", [x[a].effective.get("jm", x[a].params["jm"]) for x in idents]),
                ("Be", [x[a].effective.get("bm", x[a].params["bm"]) for x in idents])]
        if idents[0][a].resonance_hz:
            rows.append(("table mode", [x[a].resonance_hz for x in idents]))
        for label, vals in rows:
            sp, sd = spread(vals)
            tgt = MODE_SPREAD if label == "table mode" else None
            ok &= tgt is None or sp <= tgt
            print(f"{a:4} {label:12} {100 * sp:9.3f} {100 * sd:9.3f}  "
                  + (f"<= {100 * tgt:g} % {'met' if sp <= tgt else 'MISSED'}" if tgt else ""))
        ff_gains = tuple(n for n in FF_NAMES if n != "ff_time_s")
        for label, names, target in (("gains", GAIN_NAMES, GAINS_SPREAD), ("feedforward", ff_gains, None)):
            worst = (0.0, "-")
            for n in names:
                vals = [float(getattr(x[a], n)) for x in designs]
                if max(abs(v) for v in vals) > 0:
                    worst = max(worst, (spread(vals)[0], n))
            met = target is None or worst[0] <= target
            ok &= met
            print(f"{a:4} {label:12} {100 * worst[0]:9.3f} {'':>9}  "
                  + (f"<= {100 * target:g} % {'met' if met else 'MISSED'} " if target else "(reported) ")
                  + f"(largest: {worst[1]})")
        # the smoothing is often ~0 s: its spread relative to its mean says nothing, in µs it does
        tau = [1e6 * float(x[a].ff_time_s) for x in designs]
        print(f"{a:4} {'ff_time_s':12} {'':>9} {'':>9}  {min(tau):.1f} .. {max(tau):.1f} µs (reported)")
    return ok
