"""Helpers for the simulator tests: machines with one thing changed, steady-state sine fits."""

from __future__ import annotations

import math

import numpy as np

from machdr.shared import machine
from machdr.shared.machine import Machine, Realism

MCU5X = machine.load("mcu5x")
FS_HZ = MCU5X.machine.sample_rate_hz
TS_S = 1.0 / FS_HZ


def with_axis(m: Machine, name: str, **update) -> Machine:
    """A copy of the machine with fields of one axis replaced (validated again)."""
    data = m.model_dump()
    data["axes"][name].update(update)
    return machine.parse(data, "<test>")


def only_realism(m: Machine, name: str, **fields) -> Machine:
    """Realism on for one axis with only the named effects (all others zero)."""
    off = dict(encoder_counts_per_rev=0, scale_resolution_nm=0.0, position_noise_nm=0.0,
               speed_noise_rad_s=0.0, current_noise_a=0.0, coulomb_friction=0.0)
    return with_axis(m, name, realism=Realism(**{**off, **fields}).model_dump())


def sine_fit(y: np.ndarray, freq_hz: float, start: int = 0, fs_hz: float = FS_HZ) -> complex:
    """Complex amplitude a with y ≈ Im(a·e^(jωt)) + c by least squares (sin/cos/offset);
    ``y`` starts at sample ``start`` of a sine that had phase 0 at sample 0."""
    t = (start + np.arange(y.size)) / fs_hz
    w = 2 * math.pi * freq_hz * t
    basis = np.column_stack([np.sin(w), np.cos(w), np.ones_like(t)])
    s, c, _ = np.linalg.lstsq(basis, y, rcond=None)[0]
    return complex(s, c)
