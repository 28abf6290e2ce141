"""Driver registry: a name in agent.toml (``[agent] driver``) → a Driver for a machine.

    "sim"     SimulatedTNC640 (machdr.simulator), options from [sim]
    "replay"  ReplayDriver playing back a capture file, [replay] file
    "linuxcnc" LinuxCNCDriver on a running HAL session (LinuxCNC or the rig), [linuxcnc]

A real control's driver (e.g. TNC640 over LSV-2) is one more entry here; capture, publishing and
tuning do not change.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from machdr.shared.driver import Driver
from machdr.shared.errors import ConfigError
from machdr.shared.machine import Machine

from .config import AgentConfig


def _sim(machine: Machine, cfg: AgentConfig, **opts) -> Driver:
    from machdr.simulator.tnc640 import SimulatedTNC640
    return SimulatedTNC640(machine, realism=opts.get("realism", cfg.sim.realism),
                           seed=opts.get("seed", cfg.sim.seed),
                           memory_file=opts.get("memory_file", cfg.sim.memory(cfg)),
                           write_delay_s=cfg.sim.write_delay_s)


def _replay(machine: Machine, cfg: AgentConfig, **opts) -> Driver:
    from .replay import ReplayDriver
    path = opts.get("file") or cfg.path(cfg.replay.file)
    if not path:
        raise ConfigError("the replay driver needs a capture file",
                          hint="give --replay FILE or [replay] file in agent.toml")
    return ReplayDriver(machine, Path(path))


def _linuxcnc(machine: Machine, cfg: AgentConfig, **opts) -> Driver:
    from .linuxcnc import LinuxCNCDriver
    return LinuxCNCDriver(machine, cfg.linuxcnc)


DRIVERS: dict[str, Callable[..., Driver]] = {"sim": _sim, "replay": _replay, "linuxcnc": _linuxcnc}


def open_driver(name: str, machine: Machine, cfg: AgentConfig, **opts) -> Driver:
    """A driver by registry name; ``opts`` override the config (None values are ignored)."""
    if name not in DRIVERS:
        raise ConfigError(f"unknown driver {name!r}", hint=f"use one of {', '.join(DRIVERS)}")
    return DRIVERS[name](machine, cfg, **{k: v for k, v in opts.items() if v is not None})
