"""The HAL rig: a machine file's axes as a real LinuxCNC HAL session (``machdr-sim hal-rig``).

Per axis, in one servo thread at the machine's ``sample_rate_hz`` (docs/linuxcnc.md)::

    streamer.N → gate-<a> → pid-<a>-pos → mux-<a>-vel → pid-<a>-vel → bq-<a>-0..3
               → sampler.N (scaled) → plant-<a> (machdr_plant, last)

and on linear axes ``sched-<a>`` (machdr_sched, first) between the position feedback and the pids'
gain pins, so that the driver can run scheduled settings.

LinuxCNC's own ``pid``, ``mux2``, ``biquad``, ``scale``, ``streamer`` and ``sampler`` components;
the plant is one component compiled with ``halcompile``, integrating the continuous model of
docs/model.md exactly (zero-order hold) in ``substeps`` (≥ 5) steps per servo period. It runs
in the servo thread, after the controllers, rather than in a thread of its own: two
non-realtime uspace threads interleave by wall-clock timing, so the servo samples would see the
plant at a random phase; in one thread the plant's substeps are in lock-step with the servo
period, as on a drive whose current loop runs faster than its position loop.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import pwd
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path


from machdr.agent.hal import GATE_BUILD, GATE_COMP, INSTALL_HINT, SAMPLE_CFG, SAMPLE_SCALE, STREAM_CFG, Hal
from machdr.agent.halsettings import AxisNames, hal_settings
from machdr.agent import halschedule
from machdr.agent.config import LinuxcncAxis, LinuxcncSection
from machdr.shared.errors import ConfigError, DriverError
from machdr.shared.machine import Axis, Machine

from . import engine

log = logging.getLogger(__name__)

PLANT_BUILD = 1
MIN_SUBSTEPS = 5
MAX_DELAY_SUBSTEPS = 254     # the plant's delay buffer holds 256 substep commands
MODULES = Path("/usr/lib/linuxcnc/modules")
START_TIMEOUT_S = 30.0

PLANT_COMP = r'''component machdr_plant "Machine Dr. rig: one feed drive's plant, exact zero-order hold in substeps";
description """One feed drive of a Machine Dr. machine file (docs/model.md): a two-mass linear axis
(states motor angle, motor speed, table position, table speed, current) or a rigid rotary axis (motor angle,
speed, current), with the first-order current loop and a dead time. The matrices are computed by
machdr-sim hal-rig (docs/linuxcnc.md). With velocity-mode set the drive's own PI velocity loop runs here.""";
pin in float current_cmd "current command from the HAL velocity loop, A";
pin in float speed_cmd "speed command, rad/s (velocity-mode drives only)";
pin out float position "measured position: table (m) on linear axes, axis angle (rad) on rotary ones";
pin out float speed "measured motor speed, rad/s";
pin out float current "measured motor current, A";
pin out float drive_current_cmd "current command of the drive's own velocity loop (velocity mode), A";
pin out u32 periods "servo periods run";
param rw u32 nstate = 5 "number of states (5 linear, 3 rotary)";
param rw u32 substeps = 5 "plant substeps per servo period";
param rw u32 delay = 0 "whole substeps of pure dead time";
param rw float phi_##[25] "state transition over one substep, row-major";
param rw float ga_#[5] "input matrix of the early part of a substep (previous delayed command)";
param rw float gb_#[5] "input matrix of the late part of a substep";
param rw float gf_#[5] "friction input matrix";
param rw u32 ipos = 2 "state index of the measured position";
param rw u32 ifric = 3 "state index of the speed friction acts against";
param rw float r = 1 "R = lead/2pi, m/rad (1 on rotary axes)";
param rw float init_pos = 0 "start position, m or rad";
param rw float friction = 0 "Coulomb friction, N (linear) or N.m (rotary)";
param rw float v_eps = 1 "tanh smoothing speed of the friction";
param rw float pos_quant = 0 "position resolution, m or rad";
param rw float speed_quant = 0 "speed resolution, rad/s";
param rw float pos_noise = 0 "position noise, standard deviation";
param rw float speed_noise = 0 "speed noise, rad/s standard deviation";
param rw float current_noise = 0 "current noise, A standard deviation";
param rw u32 seed = 1 "noise seed";
param rw float current_limit = 0 "current clamp, A (0: none)";
param rw bit velocity_mode = 0 "the velocity loop is the drive's (speed-cmd in)";
param rw float drive_kvp = 0 "velocity-mode drive: proportional gain, A/(rad/s)";
param rw float drive_kvi = 0 "velocity-mode drive: integral gain, A/rad";
param r u32 build = 1 "version of this component";
variable double z[5];
variable double zn[5];
variable double ubuf[256];
variable double integ = 0;
variable double meas_speed = 0;
variable int started = 0;
variable rtapi_u64 rng = 0;
function _ "advance the plant by one servo period";
license "GPL";
include <rtapi_math.h>;
;;

static double uniform(rtapi_u64 *s) {
    rtapi_u64 x = *s;       /* xorshift64 */
    x ^= x << 13; x ^= x >> 7; x ^= x << 17;
    *s = x;
    return ((double)(x >> 11) + 0.5) / 9007199254740992.0;
}

static double normal(rtapi_u64 *s) {
    double u1 = uniform(s), u2 = uniform(s);   /* Box-Muller */
    return sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
}

static double quant(double v, double q) {
    return q > 0.0 ? q * rint(v / q) : v;
}

FUNCTION(_) {
    int n = nstate > 5 ? 5 : nstate, nb = delay + 2, a, b, j;
    double u;
    if (nb > 256) nb = 256;
    if (!started) {
        for (a = 0; a < 5; a++) z[a] = 0.0;
        for (a = 0; a < 256; a++) ubuf[a] = 0.0;
        z[0] = init_pos / r;
        if (n == 5) z[2] = init_pos;
        rng = 0x9E3779B97F4A7C15ULL ^ ((rtapi_u64)seed * 0x2545F4914F6CDD1DULL);
        if (rng == 0) rng = 1;
        meas_speed = 0.0;
        started = 1;
    }
    if (velocity_mode) {   /* the drive's PI, backward-Euler integral, clamping anti-windup */
        double e = speed_cmd - meas_speed, trial = integ + drive_kvi * fperiod * e;
        u = drive_kvp * e + trial;
        if (current_limit > 0.0 && u > current_limit) { u = current_limit; if (e <= 0.0) integ = trial; }
        else if (current_limit > 0.0 && u < -current_limit) { u = -current_limit; if (e >= 0.0) integ = trial; }
        else integ = trial;
        drive_current_cmd = u;
    } else {
        u = current_cmd;
    }
    if (current_limit > 0.0) u = u > current_limit ? current_limit : (u < -current_limit ? -current_limit : u);
    for (j = 0; j < (int)substeps; j++) {
        double f = 0.0;
        for (a = 0; a < nb - 1; a++) ubuf[a] = ubuf[a + 1];
        ubuf[nb - 1] = u;
        if (friction > 0.0) {   /* linearly implicit in the speed it acts on, as the simulator */
            double vk = z[ifric], th = tanh(vk / v_eps), slope = -friction / v_eps * (1.0 - th * th);
            double vfree = ga(ifric) * ubuf[0] + gb(ifric) * ubuf[1];
            for (b = 0; b < n; b++) vfree += phi(ifric * 5 + b) * z[b];
            f = (-friction * th + slope * (vfree - vk)) / (1.0 - slope * gf(ifric));
        }
        for (a = 0; a < n; a++) {
            double acc = ga(a) * ubuf[0] + gb(a) * ubuf[1] + gf(a) * f;
            for (b = 0; b < n; b++) acc += phi(a * 5 + b) * z[b];
            zn[a] = acc;
        }
        for (a = 0; a < n; a++) z[a] = zn[a];
    }
    position = quant(z[ipos] + (pos_noise > 0.0 ? pos_noise * normal(&rng) : 0.0), pos_quant);
    meas_speed = quant(z[1] + (speed_noise > 0.0 ? speed_noise * normal(&rng) : 0.0), speed_quant);
    speed = meas_speed;
    current = z[n - 1] + (current_noise > 0.0 ? current_noise * normal(&rng) : 0.0);
    periods++;
}
'''


# --- the plant's discretisation ------------------------------------------------------------------

def plant_params(axis: Axis, fs_hz: float, substeps: int, realism: bool = True) -> dict[str, float]:
    """machdr_plant's parameters for one axis: the model of docs/model.md at h = Ts/substeps.

    The servo period's hold already delays the current command by Ts/2 on average, so the pure
    dead time is delay_s − Ts/2 (as in the simulated control), split into D whole substeps and
    a fraction: inside a substep the delayed command switches from u[j−D−1] to u[j−D] after
    ``frac`` seconds (Γa the early part propagated to the substep's end, Γb the late part).
    """
    if substeps < MIN_SUBSTEPS:
        raise ConfigError(f"substeps = {substeps}: the plant must run at least {MIN_SUBSTEPS}x the "
                          "servo rate", hint=f"give --substeps {MIN_SUBSTEPS} or more")
    ts = 1.0 / fs_hz
    h = ts / substeps
    a, bu, bf = engine.continuous(axis)
    pure = max(axis.delay_s - ts / 2, 0.0)
    d = int(math.floor(pure / h + 1e-9))
    frac = pure - d * h
    frac = frac if frac > 1e-12 * h else 0.0
    if d > MAX_DELAY_SUBSTEPS:
        raise ConfigError(f"delay_s {axis.delay_s:g} s is {d} substeps; the rig holds at most "
                          f"{MAX_DELAY_SUBSTEPS}", hint="lower --substeps")
    phi, gf = engine.zoh(a, bf, h)
    phi_late, gb = engine.zoh(a, bu, h - frac)
    _, g_early = engine.zoh(a, bu, frac)
    ga = phi_late @ g_early
    n = a.shape[0]
    linear = axis.kind == "linear"
    sens = engine.sensors(axis, ts, realism)
    out: dict[str, float] = {"nstate": n, "substeps": substeps, "delay": d, "r": axis.r_m_rad,
                             "ipos": 2 if linear else 0, "ifric": 3 if linear else 1,
                             "init-pos": _start_position(axis),
                             "current-limit": axis.current_limit_a or 0.0,
                             "friction": sens.friction,
                             "v-eps": engine.friction_v_eps(axis, h) if sens.friction else 1.0,
                             "pos-quant": sens.pos_quant, "speed-quant": sens.speed_quant_rad_s,
                             "pos-noise": sens.pos_noise, "speed-noise": sens.speed_noise_rad_s,
                             "current-noise": sens.current_noise_a,
                             "seed": int(axis.realism.seed) + 1}
    for i in range(5):
        for j in range(5):
            out[f"phi-{5 * i + j:02d}"] = float(phi[i, j]) if i < n and j < n else 0.0
        for name, vec in (("ga", ga), ("gb", gb), ("gf", gf)):
            out[f"{name}-{i}"] = float(vec[i]) if i < n else 0.0
    return out


def _start_position(axis: Axis) -> float:
    """Mid-travel if zero is outside the travel, else zero (as the simulated control)."""
    t = axis.travel_si
    return 0.0 if t is None or t[0] <= 0.0 <= t[1] else 0.5 * (t[0] + t[1])


# --- the HAL file --------------------------------------------------------------------------------

def hal_text(machine: Machine, substeps: int = MIN_SUBSTEPS, realism: bool = True,
             section: LinuxcncSection | None = None) -> str:
    """The rig's HAL file: every axis of ``machine`` with the names the driver's defaults use."""
    section = section or LinuxcncSection()
    fs = float(machine.machine.sample_rate_hz)
    period_ns = int(round(1e9 / fs))
    if abs(1e9 / period_ns - fs) > 1e-6 * fs:
        raise ConfigError(f"sample_rate_hz {fs:g} is not a whole number of ns per period",
                          hint="use a rate such as 10000, 8000, 4000 or 1000 Hz")
    names = {a: AxisNames.of(machine, a, section) for a in machine.axes}
    linear = [a for a, ax in machine.axes.items() if ax.kind == "linear"]
    depth = int(2 * fs)    # 2 s of samples in each FIFO
    pids = [p for n in names.values() for p in (n.pos_pid, n.vel_pid) if p]
    bqs = [b for n in names.values() for b in n.biquads]
    lower = [a.lower() for a in machine.axes]
    scales = [f"{a}-rec-{k}" for a in lower for k in range(1, len(SAMPLE_SCALE))]
    out = [f"# Machine Dr. HAL rig of machine {machine.id!r} ({machine.machine.name}), written by",
           "# machdr-sim hal-rig (docs/linuxcnc.md). Servo thread at sample_rate_hz; the plant",
           f"# (machdr_plant) integrates {substeps} substeps per servo period.",
           f"loadrt threads name1=servo-thread period1={period_ns} fp1=1",
           f"loadrt machdr_plant names={','.join(f'plant-{a}' for a in lower)}",
           f"loadrt machdr_gate names={','.join(n.gate for n in names.values())}",
           *([f"loadrt machdr_sched names={','.join(names[a].sched for a in linear)}"] if linear else []),
           f"loadrt pid names={','.join(pids)}",
           f"loadrt mux2 names={','.join(f'mux-{a}-vel' for a in lower)}",
           f"loadrt scale names={','.join(scales)}",
           f"loadrt streamer depth={','.join([str(depth)] * len(names))} "
           f"cfg={','.join([STREAM_CFG] * len(names))}",
           f"loadrt sampler depth={','.join([str(depth)] * len(names))} "
           f"cfg={','.join([SAMPLE_CFG] * len(names))}"]
    if bqs:
        out.append(f"loadrt biquad names={','.join(bqs)}")
    for a, n in names.items():
        out += [""] + _axis_hal(machine.axes[a], a.lower(), n, fs, substeps, realism)
    out += ["", "start", "loadusr -w sleep infinity", ""]
    return "\n".join(out)


def _axis_hal(axis: Axis, a: str, n: AxisNames, fs: float, substeps: int, realism: bool) -> list[str]:
    st, sm, g, p = f"streamer.{n.streamer}", f"sampler.{n.sampler}", n.gate, f"plant-{a}"
    thread = "servo-thread"
    sched = n.sched if axis.kind == "linear" else None
    funcs = [st, *([sched] if sched else []), g, f"{n.pos_pid}.do-pid-calcs", f"mux-{a}-vel"]
    if n.vel_pid:
        funcs += [f"{n.vel_pid}.do-pid-calcs", *n.biquads]
    funcs += [f"{a}-rec-{k}" for k in range(1, len(SAMPLE_SCALE))] + [sm, p]
    out = [f"# axis {axis.kind} {a.upper()}"] + [f"addf {f} {thread}" for f in funcs]
    cur_cmd = f"{p}.drive-current-cmd"
    out += [f"net {a}-stream-speed {st}.pin.0 {g}.stream-speed",
            f"net {a}-stream-pos {st}.pin.1 {g}.stream-pos",
            f"net {a}-stream-open {st}.pin.2 {g}.stream-open",
            f"net {a}-stream-rec {st}.pin.3 {g}.stream-rec",
            f"net {a}-stream-index {st}.pin.4 {g}.stream-index",
            f"net {a}-pos-cmd {g}.pos-cmd {n.pos_pid}.command {a}-rec-1.in",
            f"net {a}-pos-fb {p}.position {n.pos_pid}.feedback {g}.feedback {a}-rec-2.in"
            + (f" {sched}.feedback" if sched else ""),
            f"net {a}-speed-from-pos {n.pos_pid}.output mux-{a}-vel.in0",
            f"net {a}-speed-inj {g}.speed-inj mux-{a}-vel.in1",
            f"net {a}-loop-open {g}.open mux-{a}-vel.sel",
            f"net {a}-rec {g}.rec {sm}.enable",
            f"net {a}-index {g}.index {sm}.pin.0",
            f"net {a}-current {p}.current {a}-rec-6.in"]
    if n.vel_pid:
        chain = [f"{n.vel_pid}.output", *[x for b in n.biquads for x in (f"{b}.in", f"{b}.out")]]
        out += [f"net {a}-speed-fb {p}.speed {n.vel_pid}.feedback {a}-rec-3.in",
                f"net {a}-speed-cmd mux-{a}-vel.out {n.vel_pid}.command {a}-rec-4.in"]
        for k in range(0, len(chain) - 1, 2):
            out.append(f"net {a}-current-{k // 2} {chain[k]} {chain[k + 1]}")
        cur_cmd = chain[-1]
        out.append(f"net {a}-current-cmd {cur_cmd} {p}.current-cmd {a}-rec-5.in")
    else:
        out += [f"net {a}-speed-fb {p}.speed {a}-rec-3.in",
                f"net {a}-speed-cmd mux-{a}-vel.out {p}.speed-cmd {a}-rec-4.in",
                f"net {a}-current-cmd {cur_cmd} {a}-rec-5.in"]
    for k in range(1, len(SAMPLE_SCALE)):
        out += [f"setp {a}-rec-{k}.gain {SAMPLE_SCALE[k]!r}", f"net {a}-rec-{k}-out {a}-rec-{k}.out {sm}.pin.{k}"]
    for k, v in plant_params(axis, fs, substeps, realism).items():
        out.append(f"setp {p}.{k} {v!r}")
    if not n.vel_pid:
        out += [f"setp {p}.velocity-mode 1", f"setp {p}.drive-kvp {float(axis.gains.kvp)!r}",
                f"setp {p}.drive-kvi {float(axis.gains.kvi)!r}"]
    fe = axis.max_following_error_si or 0.0
    out += [f"setp {g}.r {axis.r_m_rad!r}", f"setp {g}.ferror {fe!r}",
            f"setp {g}.base {_start_position(axis)!r}", f"setp {st}.enable 0",
            f"setp {n.pos_pid}.enable 1", f"setp {n.pos_pid}.error-previous-target 0"]
    if n.vel_pid:
        out += [f"setp {n.vel_pid}.enable 1", f"setp {n.vel_pid}.error-previous-target 0"]
        if axis.current_limit_a:
            out.append(f"setp {n.vel_pid}.maxoutput {float(axis.current_limit_a)!r}")
    if sched:      # the pids' gains come from the scheduler: its one set, a schedule when written
        for out_pin, loop, pin in halschedule.GAINS:
            pid = n.pos_pid if loop == "pos" else n.vel_pid
            if pid:
                out.append(f"net {a}-{out_pin} {sched}.{out_pin} {pid}.{pin}")
    settings = hal_settings(n, axis, axis.gains, 1.0 / fs)
    if sched:
        settings = halschedule.one_set(sched, settings, n.pos_pid, n.vel_pid)
    for k, v in settings.items():
        out.append(f"setp {k} {v!r}" if isinstance(v, float) else f"setp {k} {v}")
    return out


# --- files, components, session ------------------------------------------------------------------

@dataclass(frozen=True)
class RigFiles:
    hal: Path
    comps: tuple[Path, ...]


def section_of(machine: Machine, velocity_drives: list[str] | tuple[str, ...] = ()) -> LinuxcncSection:
    """The driver's [linuxcnc] section matching a rig whose ``velocity_drives`` axes close their
    velocity loop in the (simulated) drive."""
    for a in velocity_drives:
        machine.axis(a)
    return LinuxcncSection(axes={a.upper(): LinuxcncAxis(velocity_loop="drive") for a in velocity_drives})


def write(machine: Machine, out_dir: str | Path, substeps: int = MIN_SUBSTEPS,
          realism: bool = True, velocity_drives: tuple[str, ...] = ()) -> RigFiles:
    """Write rig.hal and the three component sources into ``out_dir``."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    hal = d / "rig.hal"
    hal.write_text(hal_text(machine, substeps, realism, section_of(machine, velocity_drives)))
    comps = []
    for name, text in (("machdr_plant", PLANT_COMP), ("machdr_gate", GATE_COMP),
                       ("machdr_sched", halschedule.SCHED_COMP)):
        path = d / f"{name}.comp"
        path.write_text(text)
        comps.append(path)
    return RigFiles(hal=hal, comps=tuple(comps))


def _stamp(name: str) -> Path:
    return MODULES / f".{name}.sha256"


def installed(comp: Path) -> bool:
    """The component is installed from this very source (a stamp beside the module says so)."""
    digest = hashlib.sha256(comp.read_bytes()).hexdigest()
    so, stamp = MODULES / f"{comp.stem}.so", _stamp(comp.stem)
    return so.exists() and (not stamp.exists() or stamp.read_text().strip() == digest)


def install(comps: tuple[Path, ...], force: bool = False) -> list[str]:
    """halcompile --install the components that are missing or from another source (all with
    ``force``); needs root (or a writable modules folder). Returns the names installed. A module
    installed by hand (no stamp) is taken as it is; its ``build`` parameter is checked at start."""
    todo = [c for c in comps if force or not installed(c)]
    if not todo:
        return []
    tool = shutil.which("halcompile")
    if tool is None:
        raise DriverError("halcompile not found", hint=INSTALL_HINT)
    if not os.access(MODULES, os.W_OK):
        raise DriverError(f"{', '.join(c.stem for c in todo)} not installed in {MODULES}, which "
                          "only root may write",
                          hint=f"run once: sudo halcompile --install {' '.join(str(c) for c in todo)}")
    for c in todo:
        p = subprocess.run([tool, "--install", str(c)], capture_output=True, text=True,
                           cwd=c.parent, timeout=300)
        if p.returncode != 0:
            raise DriverError(f"halcompile {c.name} failed: {' '.join(p.stderr.split())[:300]}",
                              hint="check that linuxcnc-uspace-dev is installed")
        _stamp(c.stem).write_text(hashlib.sha256(c.read_bytes()).hexdigest() + "\n")
    return [c.stem for c in todo]


def _user(name: str | None) -> str | None:
    """The user halrun runs as: None when not root (the caller), else ``name`` or nobody."""
    if os.geteuid() != 0:
        return None
    return name or os.environ.get("SUDO_USER") or "nobody"


def _runtime(who: str | None) -> Path:
    """halrun's HOME (rtapi_app's socket lives there) and the copy of rig.hal it reads: a folder
    of the rig's user, since the rig's own folder may be one only root can enter."""
    name = who or pwd.getpwuid(os.geteuid()).pw_name
    d = Path(tempfile.gettempdir()) / f"machdr-hal-{name}"
    d.mkdir(mode=0o700, exist_ok=True)
    if who:
        pw = pwd.getpwnam(who)
        os.chown(d, pw.pw_uid, pw.pw_gid)
    return d


def _as(who: str | None, home: Path, argv: list[str]) -> list[str]:
    return ["runuser", "-u", who, "--", "env", f"HOME={home}", *argv] if who else argv


def start(machine: Machine, out_dir: str | Path, substeps: int = MIN_SUBSTEPS,
          realism: bool = True, user: str | None = None, hal: Hal | None = None,
          velocity_drives: tuple[str, ...] = ()) -> dict:
    """Write the rig, install its components if needed, run it with halrun and wait until the
    servo thread runs; the JSON document ``--start`` prints."""
    if shutil.which("halrun") is None:
        raise DriverError("halrun not found: LinuxCNC is not installed", hint=INSTALL_HINT)
    hal = hal or Hal()
    if hal.alive():
        raise DriverError("a HAL session is already running on this computer",
                          hint="stop it first (machdr-sim hal-rig --dir DIR --stop, or halrun -U)")
    files = write(machine, out_dir, substeps, realism, velocity_drives)
    install(files.comps)
    d = files.hal.parent.resolve()
    who = _user(user)                         # halrun refuses root
    home = _runtime(who)
    shutil.copyfile(files.hal, home / "rig.hal")
    if who:
        pw = pwd.getpwnam(who)
        os.chown(home / "rig.hal", pw.pw_uid, pw.pw_gid)
    log = open(d / "halrun.log", "wb")
    proc = subprocess.Popen(_as(who, home, ["halrun", "-f", str(home / "rig.hal")]),
                            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            cwd=home, env={**os.environ, "HOME": str(home)}, start_new_session=True)
    (d / "halrun.pid").write_text(json.dumps({"pid": proc.pid, "user": who, "home": str(home)}))
    try:
        _wait_running(machine, hal, proc, d)
    except BaseException:
        stop(d)
        raise
    return {"hal": str(files.hal.resolve()), "servo_hz": float(machine.machine.sample_rate_hz),
            "plant_hz": float(machine.machine.sample_rate_hz) * substeps,
            "axes": list(machine.axes), "velocity_drives": [a.upper() for a in velocity_drives],
            "pid": proc.pid, "user": who or pwd.getpwuid(os.geteuid()).pw_name}


def _wait_running(machine: Machine, hal: Hal, proc: subprocess.Popen, d: Path) -> None:
    """Until every plant has run (the thread is started) and the components are this version."""
    first = f"plant-{next(iter(machine.axes)).lower()}"
    gate = f"gate-{first[6:]}"
    sched = [f"sched-{a.lower()}.build" for a, ax in machine.axes.items() if ax.kind == "linear"][:1]
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DriverError(f"halrun ended (exit {proc.returncode}): "
                              + " ".join((d / "halrun.log").read_text(errors="replace").split())[-400:],
                              hint=f"see {d / 'halrun.log'}")
        try:
            v = hal.get([f"{first}.periods", f"{first}.build", f"{gate}.build", *sched])
        except DriverError:
            time.sleep(0.2)
            continue
        if v[f"{first}.build"] != PLANT_BUILD or v[f"{gate}.build"] != GATE_BUILD or \
                any(v[s] != halschedule.SCHED_BUILD for s in sched):
            raise DriverError("the installed machdr_plant/machdr_gate/machdr_sched are another version",
                              hint=f"reinstall: sudo halcompile --install {d}/machdr_plant.comp "
                              f"{d}/machdr_gate.comp {d}/machdr_sched.comp")
        if v[f"{first}.periods"] > 0:
            return
        time.sleep(0.1)
    raise DriverError(f"the rig's servo thread did not start in {START_TIMEOUT_S:g} s",
                      hint=f"see {d / 'halrun.log'}")


def stop(out_dir: str | Path) -> bool:
    """End the rig started in ``out_dir``; True if one ran.

    The HAL file ends in ``loadusr -w sleep infinity``: ending that sleep lets halrun finish the
    file and unload HAL itself (threads stopped, components unloaded, rtapi_app ended). Only if
    that does not happen in time is the session's process group ended.
    """
    d = Path(out_dir).resolve()
    pid_file = d / "halrun.pid"
    if not pid_file.exists():
        return False
    info = json.loads(pid_file.read_text())
    pid = int(info["pid"])
    for p in _session(pid):
        if p["cmd"][:2] == ["sleep", "infinity"]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p["pid"], signal.SIGTERM)
    if not _gone(pid, 30.0):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pid, signal.SIGTERM)
        _gone(pid, 10.0)
    if _end_rtapi(info.get("home")):      # and what it held: halrun -U frees HAL's shared memory
        subprocess.run(_as(info.get("user"), Path(info["home"]), ["halrun", "-U"]), cwd=info["home"],
                       env={**os.environ, "HOME": info["home"]}, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=30, check=False)
    pid_file.unlink(missing_ok=True)
    return True


def _end_rtapi(home: str | None) -> bool:
    """End an rtapi_app this rig left (it runs in its own session, so a halrun ended by a signal
    leaves it, and with it "Realtime already running" for the next session): the ones whose HOME
    is the rig's that have not ended by themselves after a grace period (a halrun that ended
    normally takes its rtapi_app with it), SIGTERM then SIGKILL; True if there was one."""
    if not home:
        return False
    left = _still([p for p, h in _rtapi_apps() if h == home], 10.0)
    for p in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGTERM)
    for p in _still(left, 5.0):
        log.warning("rtapi_app %d did not end on SIGTERM: killed", p)
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)
    return bool(left)


def _still(pids: list[int], timeout_s: float) -> list[int]:
    """Those of ``pids`` still running after waiting up to ``timeout_s`` for them to end."""
    deadline = time.monotonic() + timeout_s
    while True:
        alive = [p for p in pids if Path(f"/proc/{p}").exists()]
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.1)


def _procs(read) -> list:
    """``read(entry)`` of every process in /proc that gives something (None: skip it); a process
    that ends while it is read is skipped."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                got = read(entry)
            except (OSError, ValueError, IndexError):
                continue
            if got is not None:
                out.append(got)
    return out


def _rtapi_apps() -> list[tuple[int, str]]:
    """(pid, HOME) of every rtapi_app running."""
    def read(entry: Path):
        if (entry / "comm").read_text().strip() != "rtapi_app":
            return None
        env = dict(x.split("=", 1) for x in (entry / "environ").read_bytes().decode(errors="replace")
                   .split("\0") if "=" in x)
        return int(entry.name), env.get("HOME", "")
    return _procs(read)


def _session(sid: int) -> list[dict]:
    """Processes of session ``sid`` (from /proc): pid and command line."""
    def read(entry: Path):
        stat = (entry / "stat").read_text()
        if int(stat[stat.rindex(")") + 2:].split()[3]) != sid:
            return None
        cmd = (entry / "cmdline").read_bytes().split(b"\0")
        return {"pid": int(entry.name), "cmd": [c.decode() for c in cmd if c]}
    return _procs(read)


def _gone(pid: int, timeout_s: float) -> bool:
    """Wait until no process of the session is left (reaping our own child)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)
        if not _session(pid):
            return True
        time.sleep(0.1)
    return False

