"""The LinuxCNC driver: servo settings as HAL pins of LinuxCNC's pid and biquad components,
excitation through ``halstreamer``, recording through ``halsampler`` (docs/linuxcnc.md).

HAL is reached with LinuxCNC's own command-line tools as subprocesses (``halcmd``, ``halstreamer``,
``halsampler``): the ``hal`` Python module lives in Debian's dist-packages, which the project's
virtual environment does not see, and the tools are the interface LinuxCNC documents and keeps
stable across versions; they work the same beside a real machine's LinuxCNC as on the rig.

Per axis (``<a>`` lower case; names configurable in ``[linuxcnc.axes.<A>]``)::

    streamer.N ─▶ gate-<a> ─▶ pid-<a>-pos ─▶ mux ─▶ pid-<a>-vel ─▶ bq-<a>-0..3 ─▶ current command
                  (machdr_gate)                                     └▶ sampler.N (scaled)

    pid-<a>-pos.Pgain = Kpp/R,  pid-<a>-pos.FF1 = vel_ff/R     (R = lead/2π; 1 on rotary axes)
    pid-<a>-vel.Pgain = Kvp,    pid-<a>-vel.Igain = Kvi

or, where HAL has the ``machdr_sched`` component ``sched-<a>`` wired to those pins, its one set
(``sched-<a>.set-*``) or a schedule of them along the travel (agent/halschedule.py).
"""

from __future__ import annotations

import logging
import math
import os
import select
import shutil
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from machdr.shared import gains as gainset
from machdr.shared.driver import AxisState, BlockCheck, Loop, Recording
from machdr.shared.errors import DriverError, GainError
from machdr.shared.gains import FF_NAMES, Gains, Lowpass, Notch
from machdr.shared.machine import Axis, Machine
from machdr.shared.schedule import GainSchedule

from . import halschedule as hs
from .config import LinuxcncAxis, LinuxcncSection

log = logging.getLogger("machdr.agent.linuxcnc")

INSTALL_HINT = "apt-get install -y linuxcnc-uspace linuxcnc-uspace-dev"
DEFAULT_RANGE = (0.01, 100.0)   # allowed gains x machine-file gains without [bounds] (as the sim)
MAX_BIQUADS = 4
STATE_CACHE_S = 0.05            # read_state of every axis shares one halcmd call this long
TRIP = "following error limit exceeded"   # the reason of a gate trip (the simulated drive's words)
REST_S = 0.2                    # hold after an excitation before the axis counts as at rest

# streamer channel: speed rad/s, position offset m|rad, loop open, recording, sample number
STREAM_CFG = "ffbbs"
# sampler channel: sample number, then scaled floats (halsampler prints floats with 6 decimals,
# so positions are sampled in nm|nrad and speeds and currents in micro-units)
SAMPLE_CFG = "sffffff"
SAMPLE_FIELDS = ("index", "pos_cmd", "pos_fb", "speed_fb", "speed_cmd", "current_cmd", "current")
SAMPLE_SCALE = (1.0, 1e9, 1e9, 1e6, 1e6, 1e6, 1e6)

POS_OFF = ("Igain", "Dgain", "FF0", "FF2", "bias", "deadband")   # pid terms the model has not
VEL_OFF = ("Dgain", "FF0", "FF1", "FF2", "bias", "deadband")

GATE_BUILD = 2   # machdr_gate's ``build`` parameter: the driver refuses another version

GATE_COMP = r'''component machdr_gate "Machine Dr.: a streamed excitation into one axis's cascade; rest on abort";
description """Between the streamer and an axis's pid components (Machine Dr., docs/linuxcnc.md).
While abort is false and the axis is enabled and homed, pos-cmd = base + stream-pos and the
streamed speed command and loop switch pass through. On abort (set by the driver, or by the gate
itself when |pos-cmd - feedback| exceeds ferror) the position loop stays open while the injected
speed ramps to zero over ramp-s (pos-cmd integrating it), then the position loop holds pos-cmd.
The filter-* parameters keep the design of each current-setpoint biquad, which halcmd's 7 printed
digits of its coefficients cannot give back.""";
pin in float stream_speed "injected speed command, rad/s";
pin in float stream_pos "position command offset from base, m or rad";
pin in bit stream_open "true: position loop open (velocity-loop excitation)";
pin in bit stream_rec "true: the sample belongs to the excitation (sampler enable)";
pin in s32 stream_index "sample number of the excitation";
pin in float base "position command without excitation (motion's command), m or rad";
pin in float feedback "measured position, m or rad";
pin in bit enabled = 1 "the axis is enabled (amplifier enable)";
pin in bit homed = 1 "the axis is homed";
pin io bit abort "true: rest the axis and ignore the stream (set by the gate on a trip)";
pin out float pos_cmd "position command to the position loop, m or rad";
pin out float speed_inj "injected speed command, rad/s";
pin out bit open "true: the speed command is speed-inj (position loop open)";
pin out bit rec "sampler enable";
pin out s32 index "sample number passed to the sampler";
pin out float ferror_now "position command minus feedback, m or rad";
pin out bit tripped "the following error exceeded ferror (cleared when abort is released)";
pin out bit resting "the gate is bringing the axis to rest or holding it";
param rw float ferror = 0 "following-error trip, m or rad (0: none)";
param rw float r = 1 "R = lead/2pi, m/rad (1 on rotary axes)";
param rw float ramp_s = 0.05 "time over which an injected speed is ramped to zero on abort, s";
param rw u32 filter_type_#[4] "design of biquad i: 0 none, 1 notch, 2 lowpass";
param rw float filter_freq_#[4] "notch centre or lowpass natural frequency, Hz";
param rw float filter_width_#[4] "notch -3 dB width (Hz) or lowpass damping";
param rw float filter_depth_#[4] "notch depth, dB";
param r u32 build = 2 "version of this component";
variable double v0 = 0;
variable int ticks = 0;
variable int k = 0;
variable int nramp = 0;
function _ "pass the stream or rest the axis";
license "GPL";
include <rtapi_math.h>;
;;
FUNCTION(_) {
    if (!(abort || !enabled || !homed)) {
        pos_cmd = base + stream_pos;
        speed_inj = stream_speed;
        open = stream_open;
        rec = stream_rec;
        index = stream_index;
        resting = 0;
        tripped = 0;
        ferror_now = pos_cmd - feedback;
        if (ticks < 2) {          /* the feedback is valid from the second period on */
            ticks++;
            return;
        }
        if (ferror > 0.0 && fabs(ferror_now) > ferror) {
            tripped = 1;
            abort = 1;
        }
        return;
    }
    if (!resting) {
        resting = 1;
        v0 = open ? speed_inj : 0.0;
        k = 0;
        nramp = (int)(ramp_s / fperiod + 0.5);
    }
    rec = 0;
    if (open && k < nramp) {
        k++;
        speed_inj = v0 * (1.0 - (double)k / nramp);
        pos_cmd += r * speed_inj * fperiod;
    } else {
        open = 0;
        speed_inj = 0.0;
    }
    ferror_now = pos_cmd - feedback;
}
'''


# --- HAL access --------------------------------------------------------------------------------

class Hal:
    """halcmd, halstreamer and halsampler of one HAL session, as subprocesses."""

    def __init__(self, bin_dir: str | Path = "/usr/bin", timeout_s: float = 10.0):
        self.bin = Path(bin_dir)
        self.timeout_s = timeout_s
        if not (self.bin / "halcmd").exists():
            raise DriverError(f"{self.bin / 'halcmd'} not found: LinuxCNC is not installed",
                              hint=INSTALL_HINT)

    def tool(self, name: str) -> str:
        return str(self.bin / name)

    def sampler(self, channel: int, count: int) -> subprocess.Popen:
        """halsampler for ``count`` samples, its output line-buffered (stdbuf) so that the
        samples before a trip are not left in its stdio buffer."""
        argv = [self.tool("halsampler"), "-c", str(channel), "-n", str(count)]
        stdbuf = shutil.which("stdbuf")
        return subprocess.Popen(([stdbuf, "-oL"] if stdbuf else []) + argv, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)

    def cmd(self, lines: list[str]) -> list[str]:
        """Run halcmd commands (one process); their output lines. DriverError on any error."""
        try:
            p = subprocess.run([self.tool("halcmd"), "-s", "-f"], input="\n".join(lines) + "\n",
                               capture_output=True, text=True, timeout=self.timeout_s)
        except subprocess.TimeoutExpired:
            raise DriverError(f"halcmd did not answer in {self.timeout_s:g} s",
                              hint="is the HAL session running? (halrun, or LinuxCNC)") from None
        if p.returncode != 0:
            err = " ".join((p.stderr or p.stdout).split())[:300]
            raise DriverError(f"halcmd failed: {err}",
                              hint="start the HAL session (machdr-sim hal-rig --start, or LinuxCNC) "
                              "and check the [linuxcnc] names")
        return [ln.strip() for ln in p.stdout.splitlines() if ln.strip()]

    def get(self, names: list[str]) -> dict[str, float]:
        """Values of pins or parameters (bit TRUE/FALSE as 1.0/0.0), halcmd's 7 digits."""
        out = self.cmd([f"getp {n}" for n in names])
        if len(out) != len(names):
            raise DriverError(f"halcmd returned {len(out)} values for {len(names)} names: {out[:3]}")
        return {n: _number(v) for n, v in zip(names, out)}

    def set(self, values: dict[str, float | int | bool]) -> None:
        """Write pins (unlinked) or parameters, in order, in one halcmd process."""
        if values:
            self.cmd([f"setp {n} {_text(v)}" for n, v in values.items()])

    def alive(self) -> bool:
        """A session runs: a component besides halcmd itself (which, alone, makes and drops an
        empty HAL of its own) is loaded."""
        try:
            lines = self.cmd(["show comp"])
        except DriverError:
            return False
        return any(len(ln.split()) >= 3 and not ln.split()[2].startswith("halcmd") for ln in lines)


BOUNDS_HINT = ("hold what LinuxCNC cannot run at zero in the machine file: [axes.<A>.bounds] "
               "acc_ff = [0, 0], vis_ff = [0, 0], coulomb_ff = [0, 0], ff_time_s = [0, 0], "
               "max_filters = the biquads wired (docs/linuxcnc.md)")


def _number(v: str) -> float:
    s = v.strip().upper()
    if s in ("TRUE", "FALSE"):
        return 1.0 if s == "TRUE" else 0.0
    try:
        return float(int(s, 16)) if s.startswith("0X") else float(s)
    except ValueError:
        raise DriverError(f"halcmd returned {v!r}, not a number") from None


def _text(v) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    return repr(float(v)) if isinstance(v, float) else str(v)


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


# --- the driver --------------------------------------------------------------------------------

class LinuxCNCDriver:
    """A LinuxCNC machine (or the rig) through HAL; implements :class:`machdr.shared.driver.Driver`.

    Parameters
    ----------
    machine : the machine file (kinds, R, limits; the drive's Kvp/Kvi of velocity-mode axes
        unless ``[linuxcnc.axes.<A>]`` gives them).
    section : the agent's ``[linuxcnc]`` table.
    """

    name = "linuxcnc"

    def __init__(self, machine: Machine, section: LinuxcncSection | None = None):
        self.machine = machine
        self.section = section or LinuxcncSection()
        self.hal = Hal(self.section.bin_dir, self.section.timeout_s)
        self.sample_rate_hz = float(machine.machine.sample_rate_hz)
        self._ts_s = 1.0 / self.sample_rate_hz
        for a in self.section.axes:
            machine.axis(a)
        self._names = {a: AxisNames.of(machine, a, self.section) for a in machine.axes}
        self._status = {a: "idle" for a in machine.axes}
        self._stop = {a: threading.Event() for a in machine.axes}
        self._cache: tuple[float, dict[str, float]] = (-math.inf, {})
        self._closed = False
        self._sched: dict[str, str | None] = {a: None for a in machine.axes}
        self._check_session()
        self._sched = self._find_schedulers()

    def _check_session(self) -> None:
        """The session runs, and every configured component is there in the expected version."""
        if not self.hal.alive():
            raise DriverError("no HAL session is running", hint="start LinuxCNC, or the rig: "
                              "machdr-sim hal-rig --machine FILE --dir DIR --start")
        names = [f"{n.gate}.build" for n in self._names.values()]
        for n, build in self.hal.get(names).items():
            if int(build) != GATE_BUILD:
                raise DriverError(f"{n} = {int(build)}, this driver needs machdr_gate build {GATE_BUILD}",
                                  hint="install the matching component: halcompile --install machdr_gate.comp")

    def _find_schedulers(self) -> dict[str, str | None]:
        """Per axis, the machdr_sched component that drives its pid gains, or None where HAL has
        none (or one that drives none of them): one halcmd call."""
        lines = self.hal.cmd([f"show pin {n.sched}." for n in self._names.values()]
                             + [f"show pin {pin}" for n in self._names.values()
                                for _, pin in hs.wired_pins(n.sched, n.pos_pid, n.vel_pid)])
        links = hs.wiring(lines)
        out: dict[str, str | None] = {}
        for a, n in self._names.items():
            present = any(k.startswith(f"{n.sched}.") for k in links)
            wired = present and hs.check_wiring(a, n.sched, links,
                                                hs.wired_pins(n.sched, n.pos_pid, n.vel_pid))
            out[a] = n.sched if wired else None
        builds = self.hal.get([f"{s}.build" for s in out.values() if s]) if any(out.values()) else {}
        for name, build in builds.items():
            if int(build) != hs.SCHED_BUILD:
                raise DriverError(f"{name} = {int(build)}, this driver needs machdr_sched build "
                                  f"{hs.SCHED_BUILD}",
                                  hint="install the matching component: halcompile --install machdr_sched.comp")
        return out

    def _take(self, sched: str) -> None:
        """Wait until the component has taken what was staged (its load cleared): the servo
        thread ran a period after the write, so the pids run it."""
        deadline = time.monotonic() + self.section.timeout_s
        while self.hal.get([f"{sched}.load"])[f"{sched}.load"]:
            if time.monotonic() > deadline:
                raise DriverError(f"{sched} did not take the settings in {self.section.timeout_s:g} s",
                                  hint="is the servo thread running? (halcmd show thread)")
            time.sleep(0.005)

    # --- settings ---------------------------------------------------------------------------------

    def _ax(self, axis: str) -> tuple[str, Axis, AxisNames]:
        if self._closed:
            raise DriverError("the LinuxCNC driver is closed", hint="open a new driver")
        key = str(axis).upper()
        if key not in self._names:
            raise DriverError(f"machine {self.machine.id!r} has no axis {axis!r}",
                              hint=f"use one of {', '.join(self._names)}")
        return key, self.machine.axes[key], self._names[key]

    def _drive_gains(self, key: str, axis: Axis) -> tuple[float, float]:
        c = self.section.axes.get(key) or LinuxcncAxis()
        return (c.drive_kvp if c.drive_kvp is not None else float(axis.gains.kvp),
                c.drive_kvi if c.drive_kvi is not None else float(axis.gains.kvi))

    def setting_reasons(self, axis: str, gains: Gains, schedule=None) -> list[str]:
        """Why this control cannot run ``gains`` on ``axis`` (empty: it can), without touching
        HAL: what the agent checks before it applies a recommendation. The machine file's
        bounds should exclude these, so that the cloud never designs them (docs/linuxcnc.md).
        A ``schedule`` (settings along the travel) needs the axis's machdr_sched component wired
        (found when the driver opened), and each of its points is checked as one set."""
        key, ax, names = self._ax(axis)
        if schedule is None:
            return self._set_reasons(key, ax, names, gains)
        if self._sched.get(key) is None:
            return [f"axis {key}: no machdr_sched component drives its pid gains in this HAL "
                    f"(LinuxCNC's pids run one set); wire {names.sched} as in docs/linuxcnc.md "
                    "(Scheduled settings), or tune without --schedule"]
        out = self._set_reasons(key, ax, names, gains)
        for p in schedule.points:
            out += [f"{w} (schedule point {p.position_mm:g} mm)"
                    for w in self._set_reasons(key, ax, names, p.gains)]
        return out

    def _set_reasons(self, key: str, ax: Axis, names: AxisNames, gains: Gains) -> list[str]:
        out = []
        off = [n for n in FF_NAMES if n != "vel_ff" and getattr(gains, n) != 0]
        if off:
            out.append(f"axis {key}: {', '.join(off)} cannot be set on LinuxCNC's pid cascade "
                       "(only vel_ff, as pid FF1)")
        if len(gains.filters) > len(names.biquads):
            out.append(f"axis {key}: {len(gains.filters)} filters, HAL has {len(names.biquads)} "
                       "biquads for it")
        if not names.vel_pid:
            kvp, kvi = self._drive_gains(key, ax)
            if not gainset.same(gains, {"kvp": kvp, "kvi": kvi}, names=("kvp", "kvi")):
                out.append(f"axis {key}: the velocity loop is the drive's (Kvp {kvp:g}, Kvi "
                           f"{kvi:g}); Machine Dr. cannot change it")
        return out

    def read_gains(self, axis: str) -> Gains:
        """The settings HAL runs now (halcmd getp of the pids' pins, 7 significant digits): with
        a schedule, those at the position the axis is at."""
        key, ax, names = self._ax(axis)
        return settings_of(names, ax, self.hal.get(read_names(names)), self._ts_s,
                           self._drive_gains(key, ax))

    def write_gains(self, axis: str, gains: Gains) -> None:
        """Validate (bounds as the simulated control) and write with one halcmd; GainError
        changes nothing. One set: a schedule the axis ran is switched off (in the same
        period as the new set starts)."""
        key, ax, names = self._idle(axis)
        checked = self._checked(key, ax, names, gains)
        self._cache = (-math.inf, {})
        values = hal_settings(names, ax, checked, self._ts_s)
        sched = self._sched[key]
        if sched is None:
            self.hal.set(values)
            return
        self.hal.set(hs.one_set(sched, values, names.pos_pid, names.vel_pid))
        self._take(sched)

    def read_schedule(self, axis: str) -> GainSchedule | None:
        """The settings scheduled along the travel, None where the axis runs one set (or HAL has
        no machdr_sched for it): the table the component took, read back at halcmd's 7 digits,
        with the filters HAL runs."""
        key, ax, names = self._ax(axis)
        sched = self._sched[key]
        if sched is None:
            return None
        v = self.hal.get([f"{sched}.running", f"{sched}.points", *read_names(names)])
        if not v[f"{sched}.running"]:
            return None
        common = settings_of(names, ax, v, self._ts_s, self._drive_gains(key, ax))
        count = int(v[f"{sched}.points"])
        table = self.hal.get(hs.table_names(sched, count))
        return hs.schedule_of(sched, table, count, ax.r_m_rad, common,
                              None if names.vel_pid else self._drive_gains(key, ax))

    def write_schedule(self, axis: str, schedule: GainSchedule) -> None:
        """Validate every point like one set (:meth:`write_gains`) and the points against the
        travel, then write the filters and the whole table, the enable last, in one halcmd; the
        component takes the table in one servo period (bumpless: the gains are continuous in
        the position, the pids' integrators untouched). Read back; GainError changes nothing."""
        key, ax, names = self._idle(axis)
        sched = self._sched[key]
        if not isinstance(schedule, GainSchedule):
            raise GainError(f"axis {key}: a schedule must be a GainSchedule")
        if sched is None:
            raise GainError(self.setting_reasons(key, schedule.points[0].gains, schedule=schedule)[0],
                            hint="docs/linuxcnc.md, Scheduled settings")
        why = schedule.travel_reasons(ax, key)
        if why:
            raise GainError(why[0], hint="schedule points lie inside the machine file's travel_mm")
        pts = []
        for p in schedule.points:
            try:
                pts.append(p.model_copy(update={"gains": self._checked(key, ax, names, p.gains)}))
            except GainError as exc:
                raise GainError(f"{exc} (schedule point {p.position_mm:g} mm)", hint=exc.hint) from None
        checked = GainSchedule(points=pts)
        gain_pins = {f"{pid}.{pin}" for _, loop, pin in hs.GAINS
                     for pid in [names.pos_pid if loop == "pos" else names.vel_pid] if pid}
        filters = {k: v for k, v in hal_settings(names, ax, pts[0].gains, self._ts_s).items()
                   if k not in gain_pins}
        self._cache = (-math.inf, {})
        self.hal.set({**filters, **hs.table(sched, checked, ax.r_m_rad, names.vel_pid is not None)})
        self._take(sched)
        back = self.read_schedule(key)
        if back is None or not back.same(checked):
            raise DriverError(f"axis {key}: {sched} runs {back.text() if back else 'no schedule'} "
                              f"after writing {checked.text()}",
                              hint=f"check {sched}'s table (halcmd show param {sched})")

    def _idle(self, axis: str) -> tuple[str, Axis, AxisNames]:
        key, ax, names = self._ax(axis)
        if self._status[key] == "exciting":
            raise DriverError(f"axis {key} is exciting; gains cannot change now",
                              hint="wait for the excitation to end or stop the axis")
        return key, ax, names

    def _checked(self, key: str, ax: Axis, names: AxisNames, gains: Gains) -> Gains:
        checked = gainset.check(ax, gains, DEFAULT_RANGE, self.sample_rate_hz)
        why = self._set_reasons(key, ax, names, checked)
        if why:
            raise GainError(why[0], hint=BOUNDS_HINT)
        return checked

    def read_state(self, axis: str) -> AxisState:
        """Position, following error, motor speed and current from the signals the sampler
        records (its input pins), the gate's trip and the settings. Every axis is read in one
        halcmd call and kept for STATE_CACHE_S, so a monitor reading each axis in turn costs one
        subprocess, not one per axis."""
        key, ax, names = self._ax(axis)
        now = time.monotonic()
        if now - self._cache[0] > STATE_CACHE_S:
            want = [n for a in self._names for n in self._state_names(self._names[a])]
            self._cache = (now, self.hal.get(want))
        v = self._cache[1]
        sm = f"sampler.{names.sampler}"
        sig = {f: v[f"{sm}.pin.{i}"] / s for i, (f, s) in enumerate(zip(SAMPLE_FIELDS, SAMPLE_SCALE)) if i}
        status = "fault" if v[f"{names.gate}.tripped"] else self._status[key]
        gains = settings_of(names, ax, v, self._ts_s, self._drive_gains(key, ax))
        return AxisState(axis=key, position=sig["pos_fb"], following_error=sig["pos_cmd"] - sig["pos_fb"],
                         speed_rad_s=sig["speed_fb"], current_a=sig["current"], gains=gains,
                         state=status)

    @staticmethod
    def _state_names(names: AxisNames) -> list[str]:
        sm = f"sampler.{names.sampler}"
        return [*(f"{sm}.pin.{i}" for i in range(1, len(SAMPLE_FIELDS))), f"{names.gate}.tripped",
                *read_names(names)]

    # --- motion -----------------------------------------------------------------------------------

    def excite(self, axis: str, loop: Loop, command: np.ndarray,
               check: BlockCheck | None = None, block: int = 1000) -> Recording:
        """Stream ``command`` (rad/s in the velocity loop, m or rad relative to the held position
        in the position loop) and record it sample by sample; ``check`` may abort after a block."""
        key, ax, names = self._ax(axis)
        if loop not in ("velocity", "position"):
            raise DriverError(f"unknown loop {loop!r}", hint="use 'velocity' or 'position'")
        if block < 1:
            raise DriverError(f"block must be >= 1 sample, got {block}")
        cmd = _as_command(command)
        g = names.gate
        v = self.hal.get([f"{g}.abort", f"{g}.enabled", f"{g}.homed", f"{g}.pos-cmd", f"{g}.base",
                          f"streamer.{names.streamer}.curr-depth"])
        if not v[f"{g}.enabled"] or not v[f"{g}.homed"]:
            raise DriverError(f"axis {key} is not {'enabled' if not v[f'{g}.enabled'] else 'homed'}; "
                              "Machine Dr. excites only an enabled, homed axis",
                              hint="enable and home the machine in LinuxCNC first")
        if v[f"{g}.abort"]:
            raise DriverError(f"axis {key}: {g}.abort is set (a previous excitation did not end)",
                              hint=f"stop the axis (driver.stop) or setp {g}.abort 0 when at rest")
        start = v[f"{g}.pos-cmd"]
        lines = _stream(loop, cmd, start - v[f"{g}.base"], ax.r_m_rad, self._ts_s,
                        int(REST_S * self.sample_rate_hz))   # (count, text chunks)
        self._status[key] = "exciting"
        self._cache = (-math.inf, {})
        self._stop[key].clear()
        tripped = False
        try:
            rec = self._run(key, ax, names, loop, cmd, lines, start, check, block)
            tripped = rec.reason.startswith(TRIP)
            return rec
        finally:   # a trip shows as "fault" until the next excitation (the gate is released)
            self._status[key] = "fault" if tripped else "idle"
            self._cache = (-math.inf, {})

    def _run(self, key, ax, names, loop, cmd, lines, start, check, block) -> Recording:
        n = cmd.size
        self._flush_sampler(names)
        st = f"streamer.{names.streamer}"
        self.hal.set({f"{st}.enable": 0})
        feeder = subprocess.Popen([self.hal.tool("halstreamer"), "-c", str(names.streamer)],
                                  stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
        count, chunks = lines
        writer = threading.Thread(target=_feed, args=(feeder, chunks), daemon=True)
        writer.start()
        reader = _Lines(self.hal.sampler(names.sampler, n))
        rows: list[np.ndarray] = []
        reason = ""
        try:
            self._prefill(st, min(count, int(self.section.prefill_s * self.sample_rate_hz)), feeder)
            self.hal.set({f"{st}.enable": 1})
            done = 0
            while done < n and not reason:
                chunk = self._read(reader, min(block, n - done), names)
                if chunk is None:           # the gate stopped recording: a trip
                    reason = self._trip_reason(names, done)
                    break
                rows.append(chunk)
                done += chunk.shape[0]
                if check is not None:
                    part = cmd[done - chunk.shape[0]:done]
                    why = check(_recording(key, loop, self.sample_rate_hz, chunk, start, part))
                    if why:
                        reason = str(why)
                if not reason and self._stop[key].is_set():
                    reason = "stop requested"
            if reason:
                self._abort(names)
        except BaseException:
            self._abort(names)
            raise
        finally:
            _end(reader.proc)
            self._finish(names, feeder, writer)
        data = np.concatenate(rows) if rows else np.zeros((0, len(SAMPLE_FIELDS)))
        return _recording(key, loop, self.sample_rate_hz, data, start, cmd[:data.shape[0]],
                          reason=reason)

    def _prefill(self, st: str, want: int, feeder: subprocess.Popen) -> None:
        """Wait until the streamer holds ``want`` lines (or the feeder has ended)."""
        deadline = time.monotonic() + self.section.timeout_s
        while time.monotonic() < deadline:
            if self.hal.get([f"{st}.curr-depth"])[f"{st}.curr-depth"] >= want or feeder.poll() is not None:
                return
            time.sleep(0.02)
        raise DriverError(f"{st} did not fill in {self.section.timeout_s:g} s",
                          hint="is halstreamer allowed to attach to the HAL session?")

    def _read(self, reader: "_Lines", count: int, names: AxisNames) -> np.ndarray | None:
        """``count`` samples from halsampler, unscaled to SI (fewer if the gate stopped the
        recording, a trip; None if it stopped before any)."""
        lines: list[str] = []
        deadline = time.monotonic() + self.section.timeout_s
        while len(lines) < count:
            got = reader.lines(count - len(lines), 0.2)
            if got is None:
                raise DriverError("halsampler ended early: " + reader.error()[:200])
            # halsampler notes a gap in its tags as "overrun": the sample numbers show any loss
            lines += [ln for ln in got if not ln.startswith("overrun")]
            if got:
                deadline = time.monotonic() + self.section.timeout_s
                continue
            g = names.gate
            v = self.hal.get([f"{g}.abort", f"{g}.rec"])
            if v[f"{g}.abort"] and not v[f"{g}.rec"]:
                lines += [ln for ln in reader.lines(count - len(lines), 0.05) or []
                          if not ln.startswith("overrun")]
                break
            if time.monotonic() > deadline:
                raise DriverError(f"no sample from sampler.{names.sampler} in {self.section.timeout_s:g} s",
                                  hint="is the servo thread running? (halcmd show thread)")
        if not lines:
            return None
        try:
            out = np.array(" ".join(lines).split(), float).reshape(len(lines), len(SAMPLE_FIELDS))
        except ValueError:
            raise DriverError(f"halsampler printed {lines[0]!r}..., not {len(SAMPLE_FIELDS)} numbers "
                              "a line", hint=f"the sampler channel must be cfg={SAMPLE_CFG}") from None
        return out / np.asarray(SAMPLE_SCALE)

    def _trip_reason(self, names: AxisNames, done: int) -> str:
        g = names.gate
        v = self.hal.get([f"{g}.tripped", f"{g}.ferror"])
        if v[f"{g}.tripped"]:
            return f"{TRIP} ({g}.ferror {v[f'{g}.ferror']:.6g}) at sample {done}"
        return f"{g}.abort set outside the driver at sample {done}"

    def _abort(self, names: AxisNames) -> None:
        try:
            self.hal.set({f"{names.gate}.abort": 1})
        except DriverError as exc:
            log.error("axis %s: abort failed: %s", names.axis, exc)

    def _flush_sampler(self, names: AxisNames) -> None:
        """Drop samples a previous, aborted recording left in the sampler's FIFO."""
        left = int(self.hal.get([f"sampler.{names.sampler}.curr-depth"])[f"sampler.{names.sampler}.curr-depth"])
        if left > 0:
            subprocess.run([self.hal.tool("halsampler"), "-c", str(names.sampler), "-n", str(left)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=self.section.timeout_s)

    def _finish(self, names: AxisNames, feeder: subprocess.Popen, writer: threading.Thread) -> None:
        """Let the streamer run empty, then hold the axis where the gate has it and release the
        gate (the held command is streamed first, so nothing jumps)."""
        st, g = f"streamer.{names.streamer}", names.gate
        aborted = bool(self.hal.get([f"{g}.abort"])[f"{g}.abort"])
        if aborted:
            _end(feeder)
        writer.join(timeout=self.section.timeout_s)
        feeder.wait(timeout=self.section.timeout_s)
        self.hal.set({f"{st}.enable": 1})
        self._drain(st)
        if aborted:
            self._rest_wait(names)
            v = self.hal.get([f"{g}.pos-cmd", f"{g}.base"])
            hold = [f"0 {v[f'{g}.pos-cmd'] - v[f'{g}.base']!r} 0 0 0\n"]
            p = subprocess.Popen([self.hal.tool("halstreamer"), "-c", str(names.streamer)],
                                 stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            _feed(p, hold)
            p.wait(timeout=self.section.timeout_s)
            self._drain(st)
            self.hal.set({f"{g}.abort": 0})
        self.hal.set({f"{st}.enable": 0})
        self._flush_sampler(names)

    def _drain(self, st: str) -> None:
        deadline = time.monotonic() + self.section.timeout_s
        while self.hal.get([f"{st}.curr-depth"])[f"{st}.curr-depth"] > 0:
            if time.monotonic() > deadline:
                raise DriverError(f"{st} did not run empty", hint="is the servo thread running?")
            time.sleep(0.02)
        time.sleep(2 * self._ts_s + 0.005)     # the last line is out of the FIFO and applied

    def _rest_wait(self, names: AxisNames) -> None:
        """Wait for the gate's ramp to zero speed and the hold to settle."""
        g = names.gate
        ramp = self.hal.get([f"{g}.ramp-s"])[f"{g}.ramp-s"]
        time.sleep(ramp + REST_S)

    def stop(self, axis: str) -> None:
        """Bring the axis to rest: ends an excitation after its current block (and sets the
        gate's abort at once); at rest, nothing to do."""
        key, _, names = self._ax(axis)
        if self._status[key] == "exciting":
            self._stop[key].set()
            self._abort(names)

    def close(self) -> None:
        self._closed = True

    def __enter__(self) -> "LinuxCNCDriver":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _stream(loop: str, cmd: np.ndarray, offset0: float, r: float, ts_s: float, rest: int,
            chunk: int = 2000) -> tuple[int, Iterator[str]]:
    """Streamer lines (speed, position offset, open, rec, index) of an excitation and its rest:
    their count and the text in chunks (made as halstreamer takes them, so a long chirp is never
    held as text).

    Velocity loop: the position command is the integrated speed command R·Ts·Σ ω (what the axis
    would follow), so the loop closes on it without a jump; position loop: the offset itself.
    """
    n = cmd.size
    if loop == "velocity":
        pos = offset0 + r * ts_s * np.concatenate([[0.0], np.cumsum(cmd)[:-1]])
        speed, open_ = cmd, 1
        end = float(pos[-1] + r * ts_s * cmd[-1])
    else:
        pos, speed, open_ = offset0 + cmd, np.zeros(n), 0
        end = float(pos[-1])
    rest = max(rest, 1)

    def chunks() -> Iterator[str]:
        for a in range(0, n, chunk):
            b = min(a + chunk, n)
            yield "".join(f"{s!r} {p!r} {open_} 1 {i}\n" for s, p, i in
                          zip(speed[a:b].tolist(), pos[a:b].tolist(), range(a, b)))
        yield f"0 {end!r} 0 0 {n}\n" * rest

    return n + rest, chunks()


def _feed(p: subprocess.Popen, chunks: Iterable[str]) -> None:
    """Write the text to halstreamer's stdin (blocks while its FIFO is full), then close it."""
    try:
        for text in chunks:
            p.stdin.write(text.encode())
        p.stdin.close()
    except (BrokenPipeError, ValueError, OSError):
        pass


class _Lines:
    """Complete lines from a process's stdout, read in bulk from its file descriptor."""

    def __init__(self, proc: subprocess.Popen):
        self.proc, self.fd = proc, proc.stdout.fileno()
        self.buf, self.eof = b"", False

    def lines(self, most: int, wait_s: float) -> list[str] | None:
        """Up to ``most`` lines; waits at most ``wait_s`` for the first; None at the end of the
        output with nothing left."""
        if self.buf.count(b"\n") < 1 and not self.eof:
            ready, _, _ = select.select([self.fd], [], [], wait_s)
            if ready:
                data = os.read(self.fd, 1 << 20)
                self.buf += data
                self.eof = not data
        parts = self.buf.split(b"\n", most)
        if len(parts) <= most:          # fewer than ``most`` complete lines: keep the tail
            done, self.buf = parts[:-1], parts[-1]
        else:
            done, self.buf = parts[:most], parts[most]
        if not done and self.eof:
            return None
        return [d.decode() for d in done]

    def error(self) -> str:
        try:
            return (self.proc.stderr.read() or b"").decode(errors="replace")
        except (OSError, ValueError):
            return ""


def _end(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.kill()
    try:
        p.wait(timeout=5)
    except subprocess.TimeoutExpired:
        pass


def _recording(axis: str, loop: str, fs_hz: float, data: np.ndarray, start: float,
               cmd: np.ndarray, reason: str = "") -> Recording:
    """A Recording from sampler rows (SI); the sample numbers must run without a gap."""
    col = {f: data[:, i] for i, f in enumerate(SAMPLE_FIELDS)}
    if data.shape[0]:
        idx = col["index"].astype(np.int64)
        if np.any(np.diff(idx) != 1):
            gap = int(np.flatnonzero(np.diff(idx) != 1)[0])
            raise DriverError(f"axis {axis}: samples {idx[gap]} -> {idx[gap + 1]} are not consecutive "
                              "(streamer underrun or sampler overrun)",
                              hint="raise [linuxcnc] prefill_s, or reduce the load on the machine")
    fe = col["pos_cmd"] - col["pos_fb"]
    return Recording(axis=axis, loop=loop, sample_rate_hz=fs_hz, command=np.asarray(cmd, float),
                     speed_rad_s=col["speed_fb"], position=col["pos_fb"], current_a=col["current"],
                     following_error=fe, aborted=bool(reason), reason=reason,
                     extra={"start_position": start, "current_cmd_a": col["current_cmd"]})


def _as_command(command) -> np.ndarray:
    cmd = np.asarray(command, dtype=float)
    if cmd.ndim != 1 or cmd.size == 0:
        raise DriverError(f"a command must be a non-empty 1-D series, got shape {cmd.shape}")
    if not np.all(np.isfinite(cmd)):
        raise DriverError("the command contains NaN or infinite samples")
    return cmd
