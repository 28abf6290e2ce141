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
import subprocess
import threading
import time
from typing import Iterable, Iterator

import numpy as np

from machdr.shared import gains as gainset
from machdr.shared.driver import AxisState, BlockCheck, Loop, Recording, as_command
from machdr.shared.errors import DriverError, GainError
from machdr.shared.gains import FF_NAMES, Gains
from machdr.shared.machine import Axis, Machine
from machdr.shared.schedule import GainSchedule

from . import halschedule as hs
from .hal import GATE_BUILD, SAMPLE_CFG, SAMPLE_FIELDS, SAMPLE_SCALE, Hal
from .halsettings import (BOUNDS_HINT, DEFAULT_RANGE, AxisNames, hal_settings, read_names,
                          settings_of)
from .config import LinuxcncAxis, LinuxcncSection

log = logging.getLogger("machdr.agent.linuxcnc")

STATE_CACHE_S = 0.05            # read_state of every axis shares one halcmd call this long
TRIP = "following error limit exceeded"   # the reason of a gate trip (the simulated drive's words)
REST_S = 0.2                    # hold after an excitation before the axis counts as at rest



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
        cmd = as_command(command)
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
