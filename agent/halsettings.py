"""The servo settings as HAL values of LinuxCNC's pid and biquad components, both ways: the
pins and parameters that run a set of Gains, and the Gains that HAL values run
(docs/linuxcnc.md, "The settings in HAL")."""

from __future__ import annotations

import math
from dataclasses import dataclass

from machdr.shared.errors import DriverError
from machdr.shared.gains import Gains, Lowpass, Notch
from machdr.shared.machine import Axis, Machine

from .config import LinuxcncAxis, LinuxcncSection

DEFAULT_RANGE = (0.01, 100.0)   # allowed gains x machine-file gains without [bounds] (as the sim)
MAX_BIQUADS = 4
POS_OFF = ("Igain", "Dgain", "FF0", "FF2", "bias", "deadband")   # pid terms the model has not
VEL_OFF = ("Dgain", "FF0", "FF1", "FF2", "bias", "deadband")

BOUNDS_HINT = ("hold what LinuxCNC cannot run at zero in the machine file: [axes.<A>.bounds] "
               "acc_ff = [0, 0], vis_ff = [0, 0], coulomb_ff = [0, 0], ff_time_s = [0, 0], "
               "max_filters = the biquads wired (docs/linuxcnc.md)")


# --- names -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class AxisNames:
    """The HAL names of one axis's cascade."""

    axis: str
    pos_pid: str
    vel_pid: str | None           # None: the velocity loop is the drive's
    gate: str
    sched: str                    # machdr_sched, where HAL has it (scheduled settings)
    biquads: tuple[str, ...]
    streamer: int
    sampler: int

    @classmethod
    def of(cls, machine: Machine, axis: str, section: LinuxcncSection) -> "AxisNames":
        a = axis.lower()
        c = section.axes.get(axis) or LinuxcncAxis()
        place = list(machine.axes).index(axis)
        hal_vel = c.velocity_loop == "hal"
        bq = tuple(c.biquads) if c.biquads is not None else (
            tuple(f"bq-{a}-{i}" for i in range(MAX_BIQUADS)) if hal_vel else ())
        if len(bq) > MAX_BIQUADS:
            raise DriverError(f"axis {axis}: {len(bq)} biquads, at most {MAX_BIQUADS}")
        return cls(axis=axis, pos_pid=c.pos_pid or f"pid-{a}-pos",
                   vel_pid=(c.vel_pid or f"pid-{a}-vel") if hal_vel else None,
                   gate=c.gate or f"gate-{a}", sched=c.sched or f"sched-{a}", biquads=bq,
                   streamer=place if c.streamer is None else c.streamer,
                   sampler=place if c.sampler is None else c.sampler)


# --- settings <-> HAL ----------------------------------------------------------------------------

def biquad_coefficients(f, ts_s: float) -> tuple[float, float, float, float, float]:
    """(n0, n1, n2, d1, d2) of LinuxCNC's biquad H(z) = (n0 + n1 z⁻¹ + n2 z⁻²)/(1 + d1 z⁻¹ + d2 z⁻²)
    for a Notch or Lowpass: Tustin's transform prewarped at the filter's frequency (as the
    simulated control's filters, docs/linuxcnc.md)."""
    num, den = f.sections()
    wn = 2 * math.pi * f.freq_hz
    k = wn / math.tan(wn * ts_s / 2)
    t = lambda c: (c[0] + c[1] * k + c[2] * k * k, 2 * c[0] - 2 * c[2] * k * k,  # noqa: E731
                   c[0] - c[1] * k + c[2] * k * k)
    b, a = t(num), t(den)
    return b[0] / a[0], b[1] / a[0], b[2] / a[0], a[1] / a[0], a[2] / a[0]


def hal_settings(names: AxisNames, axis: Axis, gains: Gains, ts_s: float) -> dict[str, float]:
    """The HAL values that run ``gains`` (filters disabled while their coefficients change:
    callers write the ``.enable`` pins last)."""
    r = axis.r_m_rad
    out: dict[str, float] = {f"{names.pos_pid}.Pgain": gains.kpp / r,
                             f"{names.pos_pid}.FF1": gains.vel_ff / r}
    if names.vel_pid:
        out[f"{names.vel_pid}.Pgain"] = gains.kvp
        out[f"{names.vel_pid}.Igain"] = gains.kvi
    for i, bq in enumerate(names.biquads):
        out[f"{bq}.enable"] = 0
        f = gains.filters[i] if i < len(gains.filters) else None
        n = biquad_coefficients(f, ts_s) if f is not None else (1.0, 0.0, 0.0, 0.0, 0.0)
        out.update({f"{bq}.type": 0, **{f"{bq}.{c}": v for c, v in zip(("n0", "n1", "n2", "d1", "d2"), n)}})
        g = names.gate
        out[f"{g}.filter-type-{i}"] = 0 if f is None else (1 if f.type == "notch" else 2)
        out[f"{g}.filter-freq-{i}"] = f.freq_hz if f is not None else 0.0
        out[f"{g}.filter-width-{i}"] = (f.bandwidth_hz if f.type == "notch" else f.damping) if f else 0.0
        out[f"{g}.filter-depth-{i}"] = f.depth_db if f is not None and f.type == "notch" else 0.0
    for i, bq in enumerate(names.biquads):
        if i < len(gains.filters):
            out[f"{bq}.enable"] = 1
    return out


def read_names(names: AxisNames) -> list[str]:
    p = names.pos_pid
    out = [f"{p}.Pgain", f"{p}.FF1", *(f"{p}.{x}" for x in POS_OFF), f"{p}.error-previous-target"]
    if names.vel_pid:
        v = names.vel_pid
        out += [f"{v}.Pgain", f"{v}.Igain", *(f"{v}.{x}" for x in VEL_OFF),
                f"{v}.error-previous-target"]
    for i, bq in enumerate(names.biquads):
        g = names.gate
        out += [f"{bq}.enable", *(f"{bq}.{c}" for c in ("n0", "n1", "n2", "d1", "d2")),
                *(f"{g}.filter-{p}-{i}" for p in ("type", "freq", "width", "depth"))]
    return out


def settings_of(names: AxisNames, axis: Axis, v: dict[str, float], ts_s: float,
                drive: tuple[float, float] | None) -> Gains:
    """The Gains HAL runs, from the values of :func:`read_names`; DriverError if HAL runs something
    Machine Dr. cannot express (Igain on the position pid, a biquad unlike its recorded design)."""
    r, p = axis.r_m_rad, names.pos_pid
    for pid, off in ((p, POS_OFF), (names.vel_pid, VEL_OFF)):
        if pid is None:
            continue
        for extra in off:
            if v[f"{pid}.{extra}"] != 0:
                raise DriverError(f"axis {names.axis}: {pid}.{extra} = {v[f'{pid}.{extra}']:g}; the "
                                  "model's cascade has no such term (docs/linuxcnc.md)",
                                  hint=f"setp {pid}.{extra} 0")
        if v[f"{pid}.error-previous-target"]:
            raise DriverError(f"axis {names.axis}: {pid}.error-previous-target is TRUE, which delays "
                              "the command by one servo period against the model's cascade",
                              hint=f"setp {pid}.error-previous-target 0")
    kvp, kvi = (v[f"{names.vel_pid}.Pgain"], v[f"{names.vel_pid}.Igain"]) if names.vel_pid else drive
    filters = []
    for i, bq in enumerate(names.biquads):
        if not v[f"{bq}.enable"]:
            continue
        g = names.gate
        kind = int(v[f"{g}.filter-type-{i}"])
        freq, width, depth = (v[f"{g}.filter-{q}-{i}"] for q in ("freq", "width", "depth"))
        try:
            f = (Notch(freq_hz=freq, bandwidth_hz=width, depth_db=depth) if kind == 1
                 else Lowpass(freq_hz=freq, damping=width) if kind == 2 else None)
        except ValueError:
            f = None
        want = biquad_coefficients(f, ts_s) if f is not None else None
        have = [v[f"{bq}.{c}"] for c in ("n0", "n1", "n2", "d1", "d2")]
        if want is None or not all(math.isclose(a, b, rel_tol=2e-6, abs_tol=2e-6) for a, b in zip(want, have)):
            raise DriverError(f"axis {names.axis}: biquad {bq} is enabled with coefficients "
                              f"{have} that are not the design recorded in {g}.filter-*-{i}",
                              hint="write the filters through Machine Dr., or disable the biquad")
        filters.append(f)
    return Gains(kpp=_digits7(v[f"{p}.Pgain"] * r), kvp=kvp, kvi=kvi,
                 vel_ff=min(_digits7(v[f"{p}.FF1"] * r), 1.0), filters=tuple(filters))


def _digits7(x: float) -> float:
    """``x`` to the 7 significant digits halcmd prints (a product with R has no more)."""
    return float(f"{x:.7g}")
