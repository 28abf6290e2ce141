"""The driver protocol: the only way the agent talks to a control (simulated, replay or real)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from .errors import DriverError
from .gains import Gains
from .machine import Machine
from .model import Loop


@dataclass(frozen=True)
class AxisState:
    """A snapshot of one axis: position (m or rad), following error, current, gains, state."""

    axis: str
    position: float
    following_error: float
    speed_rad_s: float
    current_a: float
    gains: Gains
    state: str  # "idle" | "exciting" | "fault"


@dataclass
class Recording:
    """Per-sample series of one excitation, SI units (positions in m, or rad on rotary axes).

    ``command`` is the injected signal: speed command in rad/s (velocity loop, position loop
    open) or position command relative to the start position (position loop).
    """

    axis: str
    loop: Loop
    sample_rate_hz: float
    command: np.ndarray
    speed_rad_s: np.ndarray
    position: np.ndarray
    current_a: np.ndarray
    following_error: np.ndarray
    aborted: bool = False
    reason: str = ""
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.command.size)


# Called after each block with the block just recorded; return a reason string to abort.
BlockCheck = Callable[[Recording], str | None]


@runtime_checkable
class Driver(Protocol):
    """Operations a control offers Machine Dr.; every method may raise DriverError."""

    machine: Machine
    name: str

    def read_gains(self, axis: str) -> Gains: ...

    def write_gains(self, axis: str, gains: Gains) -> None:
        """Validate and write; raises GainError for unsafe values and changes nothing then."""

    def read_state(self, axis: str) -> AxisState: ...

    def excite(self, axis: str, loop: Loop, command: np.ndarray,
               check: BlockCheck | None = None, block: int = 1000) -> Recording:
        """Inject ``command`` sample by sample; stop early (brought to rest) if check aborts."""

    def stop(self, axis: str) -> None:
        """Bring the axis to rest at once and end any excitation."""

    def close(self) -> None: ...


def as_command(command) -> np.ndarray:
    """A command series as every driver takes it: a finite, non-empty 1-D float array, else
    DriverError."""
    cmd = np.asarray(command, dtype=float)
    if cmd.ndim != 1 or cmd.size == 0:
        raise DriverError(f"a command must be a non-empty 1-D series, got shape {cmd.shape}")
    if not np.all(np.isfinite(cmd)):
        raise DriverError("the command contains NaN or infinite samples")
    return cmd
