"""A simulated Heidenhain TNC640 implementing the driver protocol on top of the engine."""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from machdr.shared.driver import AxisState, BlockCheck, Loop, Recording, as_command
from machdr.shared.errors import ConfigError, DriverError, GainError, SafetyAbort
from machdr.shared.files import write_atomic
from machdr.shared import gains as gainset
from machdr.shared.gains import Gains
from machdr.shared.machine import Axis, Machine
from machdr.shared.schedule import GainSchedule

from . import engine

REST_RAMP_S = 0.05      # a speed command is ramped to zero over this time when stopping
REST_HOLD_S = 0.2       # then the position loop holds the axis this long, so it is at rest
DEFAULT_RANGE = (0.01, 100.0)  # allowed gains x machine-file gains when the axis has no bounds


@dataclass
class _AxisSim:
    """One simulated axis: its discrete plant, sensors, gains and carried state."""

    name: str
    axis: Axis
    plant: engine.DiscretePlant
    sensors: engine.Sensors
    limits: engine.DriveLimits
    gains: Gains
    state: engine.State
    rng: np.random.Generator | None
    hold: float                         # position the axis holds when idle, m or rad
    last: dict = field(default_factory=dict)
    status: str = "idle"
    schedule: GainSchedule | None = None   # run instead of gains: looked up every control step
    stop_requested: bool = False


def _start_position(axis: Axis) -> float:
    """Mid-travel if zero is outside the travel, else zero."""
    t = axis.travel_si
    return 0.0 if t is None or t[0] <= 0.0 <= t[1] else 0.5 * (t[0] + t[1])


def check_gains(axis: Axis, gains, sample_rate_hz: float | None = None) -> Gains:
    """The settings as a validated :class:`Gains`, or GainError naming the offending value: gains
    finite, > 0 (kvi >= 0), inside ``axis.bounds`` where given, else 0.01x-100x the file's gains;
    feedforward and filters inside the machine file's bounds or their defaults
    (``docs/machine.md``), filter frequencies below 0.45 × Nyquist at ``sample_rate_hz``."""
    return gainset.check(axis, gains, DEFAULT_RANGE, sample_rate_hz)


def _payloads(machine: Machine, payload_kg: dict[str, float]) -> dict[str, float]:
    """{AXIS: kg} checked: a linear axis of the machine, finite, >= 0, inside mt_payload_kg."""
    out = {}
    for name, kg in payload_kg.items():
        ax = machine.axes.get(str(name).upper())
        if ax is None or ax.kind != "linear":
            raise ConfigError(f"payload on {name!r}: not a linear axis of {machine.id}",
                              hint="give a payload per linear axis, e.g. X=50")
        rng = ax.plant.mt_payload_kg
        if not (math.isfinite(kg) and kg >= 0) or (rng and not rng[0] <= kg <= rng[1]):
            raise ConfigError(f"payload {kg} kg on {name}: outside "
                              f"{list(rng) if rng else '[0, inf)'} kg",
                              hint="stay inside the machine file's plant.mt_payload_kg")
        out[str(name).upper()] = float(kg)
    return out


class SimulatedTNC640:
    """A TNC640 with every axis of ``machine`` simulated at the machine's sample rate.

    Parameters
    ----------
    machine : the machine file; its plant, drive and realism sections are the simulator's truth.
    realism : False switches quantisation, noise and friction off on every axis.
    seed : noise seed for all axes (each axis gets its own stream); None uses each axis's
        ``realism.seed``.
    memory_file : the control's parameter memory (JSON). A real control keeps its gains when the
        PC beside it crashes; with a file the simulated one does too: gains are loaded from it at
        start and every write is saved atomically before it takes effect.
    payload_kg : {axis: kg} a workpiece on the table of a linear axis (added to its mass mt;
        inside the machine file's ``mt_payload_kg`` where that is given).
    """

    name = "sim-tnc640"

    def __init__(self, machine: Machine, realism: bool = True, seed: int | None = None,
                 memory_file: str | Path | None = None, write_delay_s: float = 0.0,
                 payload_kg: dict[str, float] | None = None):
        self.machine = machine
        loads = _payloads(machine, payload_kg or {})
        self.write_delay_s = write_delay_s   # a real control takes tens of ms per parameter write
        self.memory_file = Path(memory_file) if memory_file else None
        self.sample_rate_hz = float(machine.machine.sample_rate_hz)
        self._ts_s = 1.0 / self.sample_rate_hz
        self._closed = False
        self._axes = {n: self._make_axis(i, n, a.at(payload_kg=loads.get(n, 0.0)), realism, seed)
                      for i, (n, a) in enumerate(machine.axes.items())}
        gains, schedules = self._load_memory()
        for name, g in gains.items():
            self._axes[name].gains = check_gains(self._axes[name].axis, g, self.sample_rate_hz)
            self._axes[name].schedule = None
        for name, sc in schedules.items():
            self._axes[name].schedule = self._checked_schedule(self._axes[name], sc)
        self._warm()

    def _warm(self) -> None:
        """Load the compiled engine now: its first call costs ~0.4 s, which would otherwise
        stall the first excitation (and the monitoring the driver's owner feeds meanwhile)."""
        ax = next(iter(self._axes.values()))
        scratch = copy.deepcopy(ax.state)   # the axis's own state and noise stream stay untouched
        engine.run(ax.plant, ax.sensors, ax.gains, ax.limits, scratch, "position",
                   np.full(2, ax.hold), None, schedule=ax.schedule)

    def _load_memory(self) -> tuple[dict[str, Gains], dict[str, GainSchedule]]:
        if not self.memory_file or not self.memory_file.exists():
            return {}, {}
        try:
            doc = json.loads(self.memory_file.read_text())
            return ({a: Gains(**g) for a, g in doc["gains"].items() if a in self._axes},
                    {a: GainSchedule(**s) for a, s in doc.get("schedules", {}).items()
                     if a in self._axes})
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise DriverError(f"parameter memory {self.memory_file} is unreadable: {exc}",
                              hint="restore it from a backup or delete it to use the machine "
                              "file's gains") from None

    def _save_memory(self, override: dict[str, Gains], schedules: dict | None = None) -> None:
        """The parameters after a write: ``override`` gains (schedule off) or ``schedules``."""
        if not self.memory_file:
            return
        gains = {n: a.gains.model_dump() for n, a in self._axes.items()}
        gains.update({n: g.model_dump() for n, g in override.items()})
        sched = {n: a.schedule for n, a in self._axes.items() if a.schedule is not None}
        sched = {n: s for n, s in {**sched, **(schedules or {})}.items() if n not in override}
        doc = {"machine": self.machine.id, "gains": gains}
        if sched:   # without one the memory keeps its old shape
            doc["schedules"] = {n: s.model_dump() for n, s in sched.items()}
        self.memory_file.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(self.memory_file, json.dumps(doc).encode())

    def _make_axis(self, index: int, name: str, axis: Axis, realism: bool,
                   seed: int | None) -> _AxisSim:
        plant = engine.discretise(axis, self._ts_s)
        sens = engine.sensors(axis, self._ts_s, realism)
        rng = np.random.default_rng([axis.realism.seed if seed is None else seed, index])
        start = _start_position(axis)
        return _AxisSim(name=name, axis=axis, plant=plant, sensors=sens,
                        limits=engine.limits(axis), gains=axis.gains, schedule=axis.schedule,
                        state=engine.initial_state(plant, start), rng=rng if sens.noisy else None,
                        hold=start, last=dict(position=start, following_error=0.0,
                                              speed_rad_s=0.0, current_a=0.0))

    # --- gains and state ---------------------------------------------------------------------

    def _ax(self, axis: str) -> _AxisSim:
        if self._closed:
            raise DriverError("the simulated TNC640 is closed", hint="open a new driver")
        key = str(axis).upper()
        if key not in self._axes:
            raise DriverError(f"machine {self.machine.id!r} has no axis {axis!r}",
                              hint=f"use one of {', '.join(self._axes)}")
        return self._axes[key]

    def read_gains(self, axis: str) -> Gains:
        """The settings (gains, feedforward, filters) the axis runs with now: with a schedule,
        those at the position it holds."""
        return self._running(self._ax(axis))

    @staticmethod
    def _running(ax: _AxisSim) -> Gains:
        return ax.gains if ax.schedule is None else ax.schedule.at(ax.hold)

    def read_schedule(self, axis: str) -> GainSchedule | None:
        """The settings scheduled along the travel, None where the axis runs one set."""
        return self._ax(axis).schedule

    def write_gains(self, axis: str, gains: Gains) -> None:
        """Validate (see :func:`check_gains`) and write; on GainError nothing is changed. One
        set of settings: a schedule the axis ran is switched off."""
        ax = self._idle(axis)
        checked = check_gains(ax.axis, gains, self.sample_rate_hz)
        if self.write_delay_s:
            time.sleep(self.write_delay_s)
        self._save_memory({ax.name: checked})
        if checked.filters != self._running(ax).filters:
            ax.state.filt[:] = 0.0      # new filters start from rest
        ax.gains, ax.schedule = checked, None

    def write_schedule(self, axis: str, schedule: GainSchedule) -> None:
        """Validate every point like one set of gains (:func:`check_gains`) and the points
        against the travel, then run ``schedule``: each control step the settings at the
        measured position. On GainError nothing is changed."""
        ax = self._idle(axis)
        checked = self._checked_schedule(ax, schedule)
        if self.write_delay_s:
            time.sleep(self.write_delay_s * len(checked.points))
        self._save_memory({}, {ax.name: checked})
        if checked.points[0].gains.filters != self._running(ax).filters:
            ax.state.filt[:] = 0.0
        ax.schedule = checked

    def _checked_schedule(self, ax: _AxisSim, schedule) -> GainSchedule:
        if not isinstance(schedule, GainSchedule):
            raise GainError(f"axis {ax.name}: a schedule must be a GainSchedule")
        why = schedule.travel_reasons(ax.axis, ax.name)
        if why:
            raise GainError(why[0], hint="schedule points lie inside the machine file's travel_mm")
        pts = [p.model_copy(update={"gains": check_gains(ax.axis, p.gains, self.sample_rate_hz)})
               for p in schedule.points]
        return GainSchedule(points=pts)

    def _idle(self, axis: str) -> _AxisSim:
        ax = self._ax(axis)
        if ax.status == "exciting":
            raise DriverError(f"axis {ax.name} is exciting; gains cannot change now",
                              hint="wait for the excitation to end or stop the axis")
        return ax

    def read_state(self, axis: str) -> AxisState:
        """Last measured position, following error, speed and current of the axis."""
        ax = self._ax(axis)
        return AxisState(axis=ax.name, gains=self._running(ax), state=ax.status,
                         **{k: float(v) for k, v in ax.last.items()})

    # --- motion ------------------------------------------------------------------------------

    def excite(self, axis: str, loop: Loop, command: np.ndarray,
               check: BlockCheck | None = None, block: int = 1000) -> Recording:
        """Inject ``command`` (rad/s in the velocity loop, m or rad relative to the held position
        in the position loop) block by block; ``check`` may abort after any block."""
        ax = self._ax(axis)
        if loop not in engine.MODES:
            raise DriverError(f"unknown loop {loop!r}", hint="use 'velocity' or 'position'")
        cmd = as_command(command)
        start = ax.hold
        series = cmd + start if loop == "position" else cmd
        return self._run(ax, loop, series, cmd, check, block, start)

    def track(self, axis: str, reference: np.ndarray, relative: bool = True,
              check: BlockCheck | None = None, block: int = 10_000) -> Recording:
        """Run a position reference (m or rad) through the closed position loop.

        With ``relative`` the reference is added to the held position, else it is absolute
        (a first sample away from the held position is a step). ``Recording.command`` is the
        reference relative to the start; ``extra["start_position"]`` is the start.
        """
        ax = self._ax(axis)
        ref = as_command(reference)
        start = ax.hold
        absolute = ref + start if relative else ref
        return self._run(ax, "position", absolute, absolute - start, check, block, start)

    def follow(self, axis: str, reference: np.ndarray) -> np.ndarray:
        """Measured position relative to the start for a reference relative to the held
        position (a ``trajectory.Tracker``); SafetyAbort if the drive tripped."""
        rec = self.track(axis, reference)
        if rec.aborted:
            raise SafetyAbort(f"axis {rec.axis}: {rec.reason}",
                              hint="lower the feed (radius or frequency) or check the gains")
        return rec.position - rec.extra["start_position"]

    def stop(self, axis: str) -> None:
        """Bring the axis to rest: ends an excitation after the current block, or holds now."""
        ax = self._ax(axis)
        if ax.status == "exciting":
            ax.stop_requested = True
            return
        self._rest(ax, hold=ax.hold)

    def close(self) -> None:
        """Bring every axis to rest and refuse further calls."""
        if self._closed:
            return
        for ax in self._axes.values():
            if ax.status != "exciting":
                self._rest(ax, hold=ax.hold)
        self._closed = True

    def __enter__(self) -> "SimulatedTNC640":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- internals ---------------------------------------------------------------------------

    def _run(self, ax: _AxisSim, loop: str, series: np.ndarray, recorded_cmd: np.ndarray,
             check: BlockCheck | None, block: int, start: float) -> Recording:
        if block < 1:
            raise DriverError(f"block must be >= 1 sample, got {block}")
        ax.status, ax.stop_requested = "exciting", False
        ax.state.ctrl[1] = start            # velocity-mode following-error reference
        ax.state.ctrl[2] = 0.0              # count of samples at the current limit
        parts: list[engine.Block] = []
        reason, done, tripped, saturated = "", 0, False, 0
        try:
            while done < series.size and not reason:
                nxt = float(series[done + block]) if done + block < series.size else None
                b = engine.run(ax.plant, ax.sensors, self._running(ax), ax.limits, ax.state, loop,
                               series[done:done + block], ax.rng, lookahead=nxt,
                               schedule=ax.schedule)
                parts.append(b)
                self._remember(ax, b)
                tripped = b.status != engine.OK
                reason = self._block_reason(ax, loop, b, recorded_cmd[done:done + b.n_done],
                                            check, block_start=done)
                done += b.n_done
            saturated = int(ax.state.ctrl[2])
        finally:  # also when check raises: the axis never stays in motion
            ax.status = "idle"
            if loop == "velocity":
                self._rest(ax, ramp_from=float(series[done - 1]) if done else 0.0)
            else:
                self._rest(ax, hold=None if reason else float(series[-1]))
            ax.status = "fault" if tripped else "idle"
        rec = self._recording(ax, loop, recorded_cmd[:done], parts, reason, start)
        rec.extra["current_limited_samples"] = saturated
        return rec

    def _block_reason(self, ax: _AxisSim, loop: str, b: engine.Block, cmd: np.ndarray,
                      check: BlockCheck | None, block_start: int) -> str:
        """Why to stop after this block ('' to go on): a drive trip, the check, or stop()."""
        if b.status != engine.OK:
            return f"{engine.STATUS_TEXT[b.status]} at sample {block_start + b.n_done - 1}"
        if check is not None:
            why = check(self._recording(ax, loop, cmd, [b], "", math.nan))
            if why:
                return str(why)
        return "stop requested" if ax.stop_requested else ""

    def _rest(self, ax: _AxisSim, ramp_from: float = 0.0, hold: float | None = None) -> None:
        """Bring the axis to rest without trips: ramp a speed command from ``ramp_from`` to
        zero, then let the position loop hold ``hold`` (None: the measured position)."""
        lim = engine.DriveLimits(current_a=ax.limits.current_a)
        if ramp_from:
            ramp = ramp_from * np.linspace(1.0, 0.0, int(REST_RAMP_S * self.sample_rate_hz) + 1)
            self._remember(ax, engine.run(ax.plant, ax.sensors, self._running(ax), lim, ax.state,
                                          "velocity", ramp, ax.rng, schedule=ax.schedule))
        ax.hold = float(ax.last["position"]) if hold is None else hold
        steady = np.full(int(REST_HOLD_S * self.sample_rate_hz), ax.hold)
        self._remember(ax, engine.run(ax.plant, ax.sensors, self._running(ax), lim, ax.state,
                                      "position", steady, ax.rng, schedule=ax.schedule))

    @staticmethod
    def _remember(ax: _AxisSim, b: engine.Block) -> None:
        if b.n_done:
            ax.last = dict(position=b.position[-1], following_error=b.following_error[-1],
                           speed_rad_s=b.speed_rad_s[-1], current_a=b.current_a[-1])

    def _recording(self, ax: _AxisSim, loop: str, cmd: np.ndarray, parts: list[engine.Block],
                   reason: str, start: float) -> Recording:
        cat = lambda name: (np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
                            if parts else np.zeros(0))
        return Recording(axis=ax.name, loop=loop, sample_rate_hz=self.sample_rate_hz,
                         command=np.asarray(cmd, float), speed_rad_s=cat("speed_rad_s"),
                         position=cat("position"), current_a=cat("current_a"),
                         following_error=cat("following_error"), aborted=bool(reason),
                         reason=reason, extra={"start_position": start})

