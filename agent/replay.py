"""A driver that plays back a recorded capture file, so capture, publish and identify run without a
control or the simulator. It implements :class:`machdr.shared.driver.Driver`.

``excite`` returns the recorded series of the loop, block by block through ``check`` like a live
drive; it refuses a command that is not the recorded one (a replay cannot answer a different
excitation). :func:`excitation_of` gives the recorded chirp settings, which the CLI uses so that a
replayed capture plans the same command.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from machdr.shared import capturefile
from machdr.shared import gains as gainset
from machdr.shared.driver import AxisState, BlockCheck, Loop, Recording
from machdr.shared.errors import DriverError
from machdr.shared.gains import Gains
from machdr.shared.machine import Machine
from machdr.shared.messages import SIGNALS, Excitation


def excitation_of(path: str | Path) -> dict[str, Excitation]:
    """The chirp settings recorded in a capture file, per loop."""
    return dict(capturefile.read_meta(path).excitation)


class ReplayDriver:
    """Plays back ``path`` (a complete capture) for the axis it was recorded on."""

    name = "replay"

    def __init__(self, machine: Machine, path: str | Path):
        self.machine = machine
        self.path = Path(path)
        self.capture = capturefile.read(self.path)
        meta = self.capture.meta
        if meta.axis not in machine.axes:
            raise DriverError(f"replay file {self.path} is of axis {meta.axis}, which machine "
                              f"{machine.id!r} does not have", hint="give the matching --machine")
        self.axis = meta.axis
        self._gains = meta.gains
        self._position = meta.start_position
        self._closed = False

    def _check_axis(self, axis: str) -> str:
        if self._closed:
            raise DriverError("the replay driver is closed", hint="open a new driver")
        if str(axis).upper() != self.axis:
            raise DriverError(f"replay file {self.path.name} holds axis {self.axis}, not {axis}",
                              hint=f"capture --axis {self.axis}")
        return self.axis

    def read_gains(self, axis: str) -> Gains:
        self._check_axis(axis)
        return self._gains

    def write_gains(self, axis: str, gains: Gains) -> None:
        """Validated like a control would: finite, positive, inside the machine file's bounds."""
        name = self._check_axis(axis)
        self._gains = gainset.check(self.machine.axes[name], gains, (0.0, math.inf))

    def read_state(self, axis: str) -> AxisState:
        self._check_axis(axis)
        return AxisState(axis=self.axis, position=self._position, following_error=0.0,
                         speed_rad_s=0.0, current_a=0.0, gains=self._gains, state="idle")

    def excite(self, axis: str, loop: Loop, command: np.ndarray,
               check: BlockCheck | None = None, block: int = 1000) -> Recording:
        self._check_axis(axis)
        rec = self.capture.recordings.get(loop)
        if rec is None:
            raise DriverError(f"replay file {self.path.name} has no {loop} loop",
                              hint=f"use --loop {' or '.join(self.capture.recordings) or 'another file'}")
        cmd = np.asarray(command, dtype=float)
        n = len(rec)
        if cmd.size < n or not np.allclose(cmd[:n], rec.command, rtol=1e-9, atol=1e-12):
            raise DriverError(f"the command differs from the one recorded in {self.path.name}",
                              hint="replay with the recorded excitation settings (the default)")
        reason, done = "", 0
        while done < n and not reason:
            part = min(done + block, n)
            blk = Recording(axis=self.axis, loop=loop, sample_rate_hz=rec.sample_rate_hz,
                            **{s: getattr(rec, s)[done:part] for s in SIGNALS})
            done = part
            if check is not None:
                reason = str(check(blk) or "")
        if not reason and rec.aborted and done == n:
            reason = f"replayed capture was aborted: {rec.reason}"
        if not reason and cmd.size > n:
            reason = f"the recording ends after {n} of {cmd.size} samples"
        if done:
            self._position = float(rec.position[done - 1])
        return Recording(axis=self.axis, loop=loop, sample_rate_hz=rec.sample_rate_hz,
                         aborted=bool(reason), reason=reason,
                         extra={"replayed_from": str(self.path)},
                         **{s: getattr(rec, s)[:done] for s in SIGNALS})

    def stop(self, axis: str) -> None:
        self._check_axis(axis)

    def close(self) -> None:
        self._closed = True
