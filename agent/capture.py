"""A capture: plan a safe chirp per loop, excite through the driver, record to one MCAP file.

    job = AxisCapture(machine, "Y", ["velocity", "position"], cfg, spool=spool)
    result = job.run(driver, out_dir)          # -> CaptureResult(path, aborted, reason, ...)

:class:`AxisCapture` is the one workflow (start, plan and check, excite and record, spool) that
the command line, the daemon and the after-apply verification use; it is made of
:func:`plan_capture` and :func:`run`.

Planning uses the analytic model (:mod:`machdr.shared.model`) to predict the excursion, peak
current and following error of each loop's chirp and, when no amplitude is configured, to choose
it (docs/capture.md, "Amplitude"). ``run`` streams every block into the file as the driver reports
it, checks it against the envelope, and in a ``finally`` brings the axis to rest, restores the
gains and finishes the file, marked aborted if anything went wrong.
"""

from __future__ import annotations

import logging
import math
import secrets
import socket
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from machdr.shared.capturefile import STEADY, CaptureWriter, Written, _software_version
from machdr.shared.chirp import Chirp, log_chirp
from machdr.shared.driver import Driver, Recording
from machdr.shared.errors import ConfigError, DriverError, MachdrError, SafetyAbort, describe
from machdr.shared.gains import Gains
from machdr.shared.machine import Axis, Machine
from machdr.shared.messages import SIGNALS, CaptureMeta, CapturePlan, Excitation, Prediction

from .config import AgentConfig, LoopExcitation
from .move import check_target, move_axis, move_back
from .prediction import auto_amplitude, predict
from .safety import Envelope, GainGuard
from .steady import SteadyPlan, plan_steady
from .spool import Spool, SpoolEntry

log = logging.getLogger("machdr.agent.capture")

LOOPS = ("velocity", "position")
Progress = Callable[[str, int, int], None]   # (loop, samples done, samples of this loop)


def amplitude_unit(axis: Axis, loop: str) -> str:
    if loop == "velocity":
        return "rad/s"
    return "m" if axis.kind == "linear" else "rad"


def units(axis: Axis) -> dict[str, str]:
    pos = "m" if axis.kind == "linear" else "rad"
    return {"command": f"rad/s (velocity loop) or {pos} relative to start (position loop)",
            "speed_rad_s": "rad/s (motor)", "position": f"{pos} (absolute)", "current_a": "A",
            "following_error": pos}


# --- planning ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class LoopPlan:
    loop: str
    chirp: Chirp
    excitation: Excitation
    prediction: Prediction


@dataclass(frozen=True)
class Plan:
    machine: Machine
    machine_id: str
    axis: str
    gains: Gains
    sample_rate_hz: float
    block: int
    start_position: float
    loops: tuple[LoopPlan, ...]
    envelope: Envelope
    plot_rate_hz: float = 1000.0
    steady: SteadyPlan | None = None     # the constant-speed segments, run after the chirps

    @property
    def duration_s(self) -> float:
        return sum(lp.prediction.duration_s for lp in self.loops) + (
            self.steady.run.prediction.duration_s if self.steady else 0.0)

    def check(self) -> None:
        """The safety pre-check: SafetyAbort if any loop's (or the constant-speed run's)
        prediction leaves the envelope."""
        if self.steady is not None:
            try:
                self.envelope.precheck(self.steady.run.prediction)
            except SafetyAbort as exc:
                raise SafetyAbort(f"constant-speed segments: {exc}".replace(" velocity loop", ""),
                                  hint="move the axis towards mid-travel, lower [limits] "
                                  "steady_excursion_mm/_deg, or set [excitation.steady] "
                                  "enabled = false") from None
        for lp in self.loops:
            self.envelope.precheck(lp.prediction)

    def summary(self) -> dict:
        """The dry-run report: per loop settings and predictions (SI and display units)."""
        ax = self.machine.axis(self.axis)
        scale, unit = (1e3, "mm") if ax.kind == "linear" else (180 / math.pi, "deg")
        loops = {}
        for lp in self.loops:
            p = lp.prediction
            loops[lp.loop] = {
                "excitation": lp.excitation.model_dump(exclude={"schema_version"}),
                f"excursion_{unit}": [p.excursion_min * scale, p.excursion_max * scale],
                "peak_current_a": p.peak_current_a,
                f"peak_following_error_{unit}": p.peak_following_error * scale,
                "duration_s": p.duration_s}
        steady = None
        if self.steady is not None:
            p, sr = self.steady.run.prediction, self.steady.run
            steady = {
                "speeds_rad_s": sr.speeds_rad_s, "hold_s": sr.hold_s, "ramp_s": sr.ramp_s,
                "settle_s": sr.settle_s,
                f"excursion_{unit}": [p.excursion_min * scale, p.excursion_max * scale],
                "peak_current_a": p.peak_current_a,
                f"peak_following_error_{unit}": p.peak_following_error * scale,
                "duration_s": p.duration_s}
        return {"machine_id": self.machine_id, "axis": self.axis, "gains": self.gains.model_dump(),
                "sample_rate_hz": self.sample_rate_hz, "duration_s": self.duration_s,
                f"start_position_{unit}": self.start_position * scale,
                "current_limit_a": ax.current_limit_a, "loops": loops,
                **({STEADY: steady} if steady is not None else {})}


def loop_names(which: str) -> list[str]:
    if which == "both":
        return list(LOOPS)
    if which not in LOOPS:
        raise ConfigError(f"unknown loop {which!r}", hint="use velocity, position or both")
    return [which]


def loop_gains(gains: Gains, loop: str) -> Gains:
    """The settings a loop is captured with: the position loop with the feedforward off (it
    does not change the feedback loops, and its current at the chirp's top frequency, growing
    as ω², would shrink the sweep to the friction's scale), the velocity loop as it runs."""
    return gains.without_ff() if loop == "position" else gains


def plan_capture(machine: Machine, axis: str, loops: Sequence[str], cfg: AgentConfig,
                 gains: Gains, start_position: float, *, duration_s: float | None = None,
                 fixed: dict[str, Excitation] | None = None,
                 machine_id: str | None = None) -> Plan:
    """Chirp settings and predictions per loop; ``fixed`` pins a loop's settings (replay)."""
    name = axis.upper()
    ax = machine.axis(name)
    fs = float(machine.machine.sample_rate_hz)
    lim = cfg.limits
    plans = []
    for loop in loops:
        lg = loop_gains(gains, loop)
        if fixed and loop in fixed:
            e = fixed[loop]
            chirp = Chirp(e.f0_hz, e.f1_hz, e.duration_s, e.amplitude, e.fade_s, e.periods)
            source = "file"
        else:
            le: LoopExcitation = getattr(cfg.excitation, loop)
            f1 = le.f1_hz if le.f1_hz is not None else 0.4 * fs / 2
            chirp = Chirp(le.f0_hz, f1, duration_s or le.duration_s, le.amplitude or 1.0,
                          max(le.fade_s, lim.min_fade_s), le.periods)
            chirp.check(fs)
            source = "config"
            if le.amplitude is None:
                chirp = replace(chirp, amplitude=auto_amplitude(ax, lg, loop, chirp, fs, lim))
                source = "auto"
        chirp.check(fs)
        exc = Excitation(loop=loop, f0_hz=chirp.f0_hz, f1_hz=chirp.f1_hz,
                         duration_s=chirp.duration_s, amplitude=chirp.amplitude,
                         amplitude_unit=amplitude_unit(ax, loop), amplitude_source=source,
                         fade_s=chirp.fade_s, periods=chirp.periods,
                         gains=None if lg.same(gains) else lg)
        plans.append(LoopPlan(loop, chirp, exc, predict(ax, lg, loop, chirp, fs)))
    env = Envelope.of(name, ax, lim, start_position)
    # the constant-speed segments go with the velocity loop's chirp; a replay has none to play
    steady = (plan_steady(ax, gains, cfg, fs)
              if cfg.excitation.steady.enabled and "velocity" in loops and not fixed else None)
    return Plan(machine=machine, machine_id=machine_id or machine.id, axis=name, gains=gains,
                sample_rate_hz=fs, block=cfg.excitation.block, start_position=start_position,
                loops=tuple(plans), envelope=env, plot_rate_hz=cfg.excitation.plot_rate_hz,
                steady=steady)


# --- running -----------------------------------------------------------------------------------

@dataclass
class CaptureResult:
    """What :func:`run` did: the file (``written``: its size, sha256 and decoded content, so no
    caller reads or hashes it again), whether it was aborted and why."""

    capture_id: str
    path: Path
    meta: CaptureMeta
    aborted: bool
    reason: str
    written: Written
    interrupted: bool = False            # Ctrl-C
    gains_restored: bool = False
    samples: dict[str, int] = field(default_factory=dict)


def new_capture_id(machine_id: str, axis: str) -> str:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return f"{machine_id}-{axis}-{stamp}-{secrets.token_hex(3)}"


def new_plan_id(machine_id: str, axis: str) -> str:
    """A capture plan's id, common to its captures (CapturePlan.plan_id)."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return f"{machine_id}-{axis}-plan-{stamp}-{secrets.token_hex(3)}"


def plan_slots(plan_id: str, positions: int, repeats: int) -> list[CapturePlan]:
    """Every capture's place in a plan of ``positions`` x ``repeats``, in the order taken: each
    position ``repeats`` times, then the next."""
    return [CapturePlan(plan_id=plan_id, position_index=i, positions=positions, repeat=r,
                        repeats=repeats) for i in range(positions) for r in range(repeats)]


def _slice(rec: Recording, a: int, b: int) -> Recording:
    return Recording(axis=rec.axis, loop=rec.loop, sample_rate_hz=rec.sample_rate_hz,
                     **{s: np.asarray(getattr(rec, s))[a:b] for s in SIGNALS})


def run(driver: Driver, plan: Plan, out_dir: str | Path, *, capture_id: str | None = None,
        progress: Progress | None = None, driver_name: str | None = None,
        payload_kg: float | None = None, capture_plan: CapturePlan | None = None) -> CaptureResult:
    """Excite each planned loop and record it; the file is written whatever happens.

    Crossing the envelope, a driver error or Ctrl-C ends the capture marked aborted (Ctrl-C sets
    ``interrupted``); the axis is brought to rest and its gains restored in every case. Errors that
    are not Machine Dr. errors are re-raised after the file is finished.
    """
    axis = plan.axis
    cid = capture_id or new_capture_id(plan.machine_id, axis)
    ax = plan.machine.axis(axis)
    guard = GainGuard(driver, axis).__enter__()
    if not guard.before.same(plan.gains):
        raise DriverError(f"axis {axis}: gains {guard.before} differ from the planned {plan.gains}",
                          hint="plan the capture again")
    meta = CaptureMeta(
        capture_id=cid, machine_id=plan.machine_id, machine_name=plan.machine.machine.name,
        axis=axis, axis_kind=ax.kind, loops=[lp.loop for lp in plan.loops], gains=guard.before,
        driver=driver_name or getattr(driver, "name", type(driver).__name__),
        sample_rate_hz=plan.sample_rate_hz, block_size=plan.block,
        excitation={lp.loop: lp.excitation for lp in plan.loops},
        predicted={lp.loop: lp.prediction for lp in plan.loops},
        start_position=plan.start_position, payload_kg=payload_kg, capture_plan=capture_plan,
        steady=plan.steady.run if plan.steady is not None else None,
        units=units(ax),
        software_version=_software_version(),
        created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), host=socket.gethostname())
    # the with closes the file on every path: a finish that fails (disk full, read-only) leaves
    # the .part closed, so it holds no space once the caller removes it
    with CaptureWriter(Path(out_dir) / f"{cid}.mcap", meta, plot_rate_hz=plan.plot_rate_hz) as writer:
        aborted, reason, interrupted, pending = False, "", False, None
        try:
            for lp in plan.loops:
                loop_aborted, loop_reason = _excite(driver, plan, lp, writer, progress)
                aborted, reason = loop_aborted, loop_reason
                if aborted:
                    break
            if plan.steady is not None and not aborted:   # after the chirps: they run as before
                aborted, reason = _excite_run(driver, plan, STEADY, "velocity", plan.steady.command,
                                              None, writer, progress)
        except KeyboardInterrupt:
            aborted, reason, interrupted = True, "interrupted by the user (Ctrl-C)", True
        except MachdrError as exc:
            aborted, reason = True, f"{type(exc).__name__}: {exc.oneline()}"
        except BaseException as exc:  # a bug or SystemExit: finish the file, then re-raise
            aborted, reason, pending = True, f"{type(exc).__name__}: {exc}", exc
        finally:
            if aborted:
                _rest(driver, axis)
            restore_error = None
            try:
                guard.restore()
            except Exception as exc:
                restore_error = exc
                reason = (reason + "; " if reason else "") + f"gains not restored: {exc}"
                aborted = True
            path = writer.finish(aborted, reason, gains_after=guard.after,
                                 gains_restored=guard.restored)
    if restore_error is not None:
        raise restore_error
    if pending is not None:
        raise pending
    log.info("capture %s written to %s (aborted=%s %s)", cid, path, aborted, reason)
    return CaptureResult(capture_id=cid, path=path, meta=meta, aborted=aborted, reason=reason,
                         written=writer.written, interrupted=interrupted,
                         gains_restored=guard.restored,
                         samples={lp.loop: writer.samples(lp.loop) for lp in plan.loops})


def _excite(driver: Driver, plan: Plan, lp: LoopPlan, writer: CaptureWriter,
            progress: Progress | None) -> tuple[bool, str]:
    """One loop: stream blocks into the writer while checking them; returns (aborted, reason)."""
    return _excite_run(driver, plan, lp.loop, lp.loop, log_chirp(lp.chirp, plan.sample_rate_hz),
                       lp.excitation.gains, writer, progress)


def _excite_run(driver: Driver, plan: Plan, key: str, loop: str, cmd: np.ndarray,
                gains: Gains | None, writer: CaptureWriter,
                progress: Progress | None) -> tuple[bool, str]:
    """One run (a loop's chirp, or the constant-speed segments: ``key`` STEADY, ``loop``
    velocity), at ``gains`` if given: stream blocks into the writer while checking them
    against the envelope; returns (aborted, reason)."""
    total = cmd.size
    writer.begin_loop(key)
    env = plan.envelope

    def check(block: Recording) -> str | None:
        writer.add_block(block, key)
        if progress:
            progress(key, writer.samples(key), total)
        return env.check_block(block)

    try:
        if gains is not None:   # restored below, or by the run's guard on abort
            _write_checked(driver, plan.axis, gains)
        rec = driver.excite(plan.axis, loop, cmd, check=check, block=plan.block)
        if gains is not None:
            _write_checked(driver, plan.axis, plan.gains)
    except KeyboardInterrupt:
        writer.end_loop(key, True, "interrupted by the user (Ctrl-C)")
        raise
    except Exception as exc:
        writer.end_loop(key, True, f"driver error: {describe(exc)}")
        raise
    done = writer.samples(key)
    if len(rec) > done:  # samples the driver did not pass to check (e.g. a block that tripped)
        for a in range(done, len(rec), plan.block):
            writer.add_block(_slice(rec, a, min(a + plan.block, len(rec))), key)
    elif len(rec) < done:
        raise DriverError(f"driver returned {len(rec)} samples but reported {done} in blocks",
                          hint="the driver breaks the protocol; report it")
    aborted = bool(rec.aborted) or len(rec) < total
    reason = rec.reason or ("" if not aborted else f"stopped after {len(rec)} of {total} samples")
    writer.end_loop(key, aborted, reason)
    if progress:
        progress(key, total, total)
    return aborted, reason


def _write_checked(driver: Driver, axis: str, gains: Gains) -> None:
    """Write an axis's settings and read them back (DriverError if they differ)."""
    driver.write_gains(axis, gains)
    now = driver.read_gains(axis)
    if not now.same(gains):
        raise DriverError(f"axis {axis}: settings read back as {now} after writing {gains}",
                          hint="check the control's parameters by hand")
    log.info("axis %s: capture runs with %s", axis, gains)


PLAN_INSET = 0.05   # of the usable travel: how far inside it a plan's ends lie (at least)


def plan_positions(job: "AxisCapture", start: "Start") -> list[float]:
    """The default capture plan (``capture --plan``): the ends of the usable travel (the travel
    less ``[limits] travel_margin``), each inset by :data:`PLAN_INSET` of it or by twice the
    chirps' (and the constant-speed segments') predicted excursion towards that end, whichever
    is more, and its middle; m or rad.
    ConfigError if the axis has no travel (or one too short for a plan)."""
    ax = job.machine.axis(job.axis)
    env = Envelope.of(job.axis, ax, job.cfg.limits, start.position)
    scale, unit = (1e3, "mm") if ax.kind == "linear" else (180 / math.pi, "deg")
    if not (math.isfinite(env.travel_lo) and math.isfinite(env.travel_hi)):
        raise ConfigError(f"axis {job.axis} has no travel in the machine file, so a plan has no ends",
                          hint=f"give the positions: --position-{unit} P (repeatable)")
    here = replace(job, position=None).plan(start, check=False)   # excursions: any start
    preds = [lp.prediction for lp in here.loops] + ([here.steady.run.prediction] if here.steady else [])
    below = -min(p.excursion_min for p in preds)
    above = max(p.excursion_max for p in preds)
    inset = PLAN_INSET * (env.travel_hi - env.travel_lo)
    lo, hi = env.travel_lo + max(inset, 2 * below), env.travel_hi - max(inset, 2 * above)
    if not lo < hi:
        raise ConfigError(f"axis {job.axis}: the usable travel [{env.travel_lo * scale:.3f}, "
                          f"{env.travel_hi * scale:.3f}] {unit} is too short for the chirps' "
                          "excursion at both ends", hint="lower the amplitude or give the positions")
    return [lo, 0.5 * (env.travel_lo + env.travel_hi), hi]


def _rest(driver: Driver, axis: str) -> None:
    try:
        driver.stop(axis)
    except Exception as exc:  # keep going: gains must still be restored and the file finished
        log.error("axis %s: stop failed: %s", axis, exc)


# --- the workflow ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Start:
    """Where the axis is before a capture: its gains and position (read on the driver's thread)."""

    gains: Gains
    position: float


@dataclass(frozen=True)
class AxisCapture:
    """One capture of one axis, the same for the command line, the daemon and the verification
    after an apply: where the axis is → plan (model prediction) and safety pre-check → excite and
    record → spool.

    All on one thread (the command line; the verification, on the daemon's driver thread)::

        result = AxisCapture(machine, "Y", ["velocity", "position"], cfg, spool=sp).run(driver, out)

    Split, so that the planning stays off the daemon's driver thread and the excitation on it::

        start = await owner.call(job.start, owner.driver)
        plan = await asyncio.to_thread(job.plan, start)
        result = await owner.exclusive("capture", axis, job.excite, owner.driver, plan, out)
        job.spool_result(result)

    The capture refuses to run if the gains changed between ``start`` and ``excite``.

    Parameters
    ----------
    machine, axis, loops, cfg : what to capture, with the agent's [excitation] and [limits].
    machine_id : the agent's id for the machine (default: the machine file's).
    duration_s : the chirp duration per loop, overriding the config.
    fixed : per-loop excitation settings to use as they are (the replay driver's recording).
    driver_name : recorded in the file (default: the driver's ``name``).
    spool : where the finished file is spooled for upload (None: not spooled).
    """

    machine: Machine
    axis: str
    loops: Sequence[str]
    cfg: AgentConfig
    machine_id: str | None = None
    duration_s: float | None = None
    fixed: dict[str, Excitation] | None = None
    driver_name: str | None = None
    spool: Spool | None = None
    position: float | None = None      # m or rad: move there first, capture, move back
    return_after: bool = True          # with ``position``: move back where the axis was
    payload_kg: float | None = None    # the load on the table, recorded in the file
    capture_plan: CapturePlan | None = None   # its place in a capture plan, recorded in the file

    def start(self, driver: Driver) -> Start:
        """The axis's gains and position now (on the driver's thread)."""
        return Start(driver.read_gains(self.axis), driver.read_state(self.axis).position)

    def plan(self, start: Start, *, check: bool = True) -> Plan:
        """The chirps and their predictions from ``start``; SafetyAbort if a prediction leaves the
        envelope (``check=False``: the dry run, which reports that instead). Any thread."""
        where = start.position if self.position is None else self.position
        if self.position is not None:
            check_target(Envelope.of(self.axis, self.machine.axis(self.axis), self.cfg.limits,
                                     start.position), self.position)
        p = plan_capture(self.machine, self.axis, self.loops, self.cfg, start.gains,
                         where, duration_s=self.duration_s, fixed=self.fixed,
                         machine_id=self.machine_id)
        if check:
            p.check()
        return p

    def excite(self, driver: Driver, plan: Plan, out_dir: str | Path,
               progress: Progress | None = None) -> CaptureResult:
        """Excite and record (:func:`run`), on the driver's thread; with ``position`` the axis
        is moved there first (the plan re-anchored where it arrived) and back afterwards, unless
        the capture was aborted (then it rests where it stopped, as after any abort)."""
        kw = dict(progress=progress, driver_name=self.driver_name, payload_kg=self.payload_kg,
                  capture_plan=self.capture_plan)
        if self.position is None:
            return run(driver, plan, out_dir, **kw)
        origin = driver.read_state(self.axis).position
        at = move_axis(driver, self.machine, self.cfg, self.axis, self.position)
        env = Envelope.of(self.axis, self.machine.axis(self.axis), self.cfg.limits, at)
        plan = replace(plan, start_position=at, envelope=env)
        result = run(driver, plan, out_dir, **kw)
        if not result.aborted and self.return_after:
            move_back(driver, self.machine, self.cfg, self.axis, origin)
        return result

    def spool_result(self, result: CaptureResult) -> SpoolEntry | None:
        """Spool the finished file for upload (aborted ones too: the cloud keeps them as
        history), from what the writer knows of it: the file is not read or hashed again."""
        return self.spool.add(result.written) if self.spool is not None else None

    def run(self, driver: Driver, out_dir: str | Path, *, plan: Plan | None = None,
            progress: Progress | None = None) -> CaptureResult:
        """Every step on this thread; ``plan``: one made (and checked) beforehand."""
        result = self.excite(driver, plan or self.plan(self.start(driver)), out_dir, progress)
        self.spool_result(result)
        return result
