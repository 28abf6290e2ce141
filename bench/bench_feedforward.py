"""Feedforward and filters designed with the gains (`tune --structure full`) against the paper's
three-gain design (p-pi) of the same machine, in the same run: circle figures from the linear
model at R 10 mm, 6000 mm/min, the group bandwidth, what the notch gains, the design time, and
the trade-off of tracking peak against following error.

Machines: the MCU-5X, and a variant nobody tuned by hand (every linear axis's table 1.6× heavier
on a coupling 0.6× as stiff, so its table modes sit lower).
"""

from __future__ import annotations

import time

from machdr.cloud import engine
from machdr.cloud import feedforward as ff
from machdr.shared import circle as circ
from machdr.shared import gains as gainset
from machdr.shared import machine
from machdr.shared.gains import FF_NAMES, ff_bounds

RADIAL_X, FOLLOW_X = 10.0, 3.0   # the targets: × smaller than p-pi
PEAKS_DB = (0.1, 0.25, 0.5, 1.0, 2.0)


def variant(m):
    """The MCU-5X with heavier tables on softer couplings (lower table modes)."""
    axes = {}
    for n, a in m.axes.items():
        if a.kind == "linear":
            a = a.model_copy(update={"plant": a.plant.model_copy(update={"mt": 1.6 * a.plant.mt,
                                                                          "k": 0.6 * a.plant.k})})
        axes[n] = a
    return m.model_copy(update={"axes": axes})


def _time(fn, repeat: int = 3) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def compare(name: str, m) -> bool:
    t_full, full = _time(lambda: engine.tune_machine(m, None, verify=False, circle=False, structure="full"))
    t_ppi, ppi = _time(lambda: engine.tune_machine(m, None, verify=False, circle=False, structure="p-pi"))
    print(f"\n{name}: group bandwidth p-pi {ppi.groups[0].bw_hz:.3f} Hz, full {full.groups[0].bw_hz:.3f} Hz; "
          f"design time p-pi {t_ppi:.2f} s, full {t_full:.2f} s (best of 3, 5 axes, no python-control check)")
    notch_gain(m, full)
    print(f"{'axis':4} {'radial p-pi':>11} {'full':>8} {'x':>7} {'follow p-pi':>11} {'full':>8} {'x':>5} "
          f"{'alone':>7} {'peak dB':>7}  settings")
    ok, missed = True, []
    for a, b in zip(full.axes, ppi.axes):
        f, p = a.predicted["tracking"], b.predicted["tracking"]
        rx, fx = p.circle_radial_um / f.circle_radial_um, p.following_um / f.following_um
        ok &= rx >= RADIAL_X and fx >= FOLLOW_X
        missed += [f"{a.axis} radial {rx:.1f}x"] if rx < RADIAL_X else []
        missed += [f"{a.axis} following {fx:.2f}x"] if fx < FOLLOW_X else []
        alone = ff.design(a.model.drive(), a.after, circ.DEFAULT_TEST, m.tuning_for(a.axis).tracking_peak_db,
                          ff_bounds(m.axes[a.axis]))   # unmatched: what the axis follows on its own
        print(f"{a.axis:4} {p.circle_radial_um:9.1f}um {f.circle_radial_um:6.2f}um {min(rx, 9999):7.0f} "
              f"{p.following_um:9.0f}um {f.following_um:6.0f}um {fx:5.2f} {alone.following_um if alone else 0:5.0f}um "
              f"{f.peak_db:7.2f}  {gainset.text(a.after).partition(' ')[2]}")
    print("  alone: the axis's own feedforward without matched tracking (the group's linear axes track")
    print("  as the worst-following one does, so that the contour is round); targets missed: "
          f"{', '.join(missed) or 'none'}")
    from machdr.simulator.cli import virtual_circle
    for plane in ("XY", "XZ"):   # the contour on the simulator (friction, quantisation, noise)
        r = {}
        for label, doc in (("p-pi", ppi), ("full", full)):
            g = {a.axis: a.after for a in doc.axes if a.axis in plane}
            r[label] = virtual_circle(m, plane, g, radius_mm=10.0, feed_mm_min=6000.0, periods=1,
                                      seed=1)
        print(f"simulated {plane} circle R 10 mm at 6000 mm/min: roundness p-pi "
              f"{r['p-pi']['roundness_um']:.1f} um, full {r['full']['roundness_um']:.1f} um "
              f"({r['p-pi']['roundness_um'] / r['full']['roundness_um']:.1f}x); largest quadrant glitch "
              f"{max(x['height_um'] for x in r['p-pi']['quadrant_glitches']):.2f} -> "
              f"{max(x['height_um'] for x in r['full']['quadrant_glitches']):.2f} um")
    return ok


def notch_gain(m, full) -> None:
    """What the notch at the limiting axis's table mode gains: its attainable bandwidth with and
    without it, and its feedforward at the group's bandwidth and at the notch's."""
    import dataclasses

    from machdr.cloud import tune
    g = full.groups[0]
    a = next(x for x in full.axes if x.axis == g.limited_by)
    if not a.after.filters:
        print(f"notch: none on {a.axis} (the limiting axis)")
        return
    ax, t = m.axes[a.axis], m.tuning_for(a.axis)
    d, lim = a.model.drive(), tune.Constraints.from_tuning(t)
    box = tune.Box.of(ax, t)
    without = tune.tune_axis(d, box, lim).best().bw_hz
    at = tune.tune_axis(d, dataclasses.replace(box, filters=a.after.filters), lim)
    high = at.best()
    f_hi = ff.design(d, gainset.Gains(**high.gains), circ.DEFAULT_TEST, t.tracking_peak_db, ff_bounds(ax))
    f_lo = ff.design(d, a.after, circ.DEFAULT_TEST, t.tracking_peak_db, ff_bounds(ax))
    print(f"notch on {a.axis} ({a.after.filters[0].freq_hz:.1f} Hz): attainable bandwidth {without:.3f} -> "
          f"{high.bw_hz:.3f} Hz; {a.axis}'s feedforward follows {f_lo.following_um:.0f} um (radial "
          f"{f_lo.radial_um:.1f}) at the group's {g.bw_hz:.3f} Hz, {f_hi.following_um:.0f} um (radial "
          f"{f_hi.radial_um:.1f}) at {high.bw_hz:.3f} Hz (the design keeps the p-pi bandwidth)")


def tradeoff(m) -> None:
    """Following error (µm) of each axis's feedforward at several tracking-peak limits, on the
    full design's gains and filters."""
    full = engine.tune_machine(m, None, verify=False, circle=False, structure="full")
    print(f"\ntrade-off on {m.id}: following error (um) at R 10 mm, 6000 mm/min against the tracking peak "
          "(each axis alone, its radial error driven to ~0)")
    print(f"{'axis':4} " + " ".join(f"{p:>7.2f}dB" for p in PEAKS_DB))
    for a in full.axes:
        g = a.after.update(**{n: 0.0 for n in FF_NAMES})
        row = []
        for p in PEAKS_DB:
            f = ff.design(a.model.drive(), g, circ.DEFAULT_TEST, p, ff_bounds(m.axes[a.axis]))
            row.append(f"{f.following_um:9.1f}" if f else f"{'-':>9}")
        print(f"{a.axis:4} " + " ".join(row))


def main() -> bool:
    m = machine.load("mcu5x")
    ok = compare("mcu5x", m)
    v = variant(m)
    ok_v = compare("mcu5x, heavier tables on softer couplings", v)
    tradeoff(m)
    print(f"\ntargets (radial >= {RADIAL_X:g}x and following >= {FOLLOW_X:g}x smaller on every axis): "
          f"mcu5x {'met' if ok else 'NOT met'}, variant {'met' if ok_v else 'NOT met'}")
    return ok and ok_v


if __name__ == "__main__":
    raise SystemExit(0 if main() else 1)
