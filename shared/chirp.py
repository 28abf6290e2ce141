"""Excitation design: logarithmic sine chirp with fade in/out, as TNCopt injects it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError

HINT = "check [excitation] in agent.toml (see deploy/agent.toml) and the --duration-s given"


@dataclass(frozen=True)
class Chirp:
    """A logarithmic sine sweep from ``f0_hz`` to ``f1_hz`` (the excitation's settings)."""

    f0_hz: float = 1.0
    f1_hz: float = 2000.0
    duration_s: float = 20.0
    amplitude: float = 1.0      # rad/s (velocity loop) or m / rad (position loop)
    fade_s: float = 0.05        # cosine fade in and out, s
    periods: int = 1            # repeated sweeps, for averaging

    def check(self, fs_hz: float) -> None:
        """Raise ConfigError if the sweep cannot be sampled at ``fs_hz``."""
        if not 0 < self.f0_hz < self.f1_hz:
            raise ConfigError(f"chirp needs 0 < f0_hz < f1_hz, got {self.f0_hz}, {self.f1_hz}",
                              hint=HINT)
        if self.f1_hz >= fs_hz / 2:
            raise ConfigError(f"chirp f1_hz {self.f1_hz} must be below half the sample rate "
                              f"({fs_hz / 2:g} Hz)", hint=HINT)
        if self.duration_s <= 0 or self.periods < 1 or self.amplitude <= 0:
            raise ConfigError("chirp duration_s, amplitude and periods must be positive", hint=HINT)
        if 2 * self.fade_s >= self.duration_s:
            raise ConfigError(f"chirp fade_s {self.fade_s:g} s must be shorter than half the "
                              f"duration ({self.duration_s:g} s)", hint=HINT)

    def samples(self, fs_hz: float) -> int:
        return int(round(self.duration_s * fs_hz)) * self.periods


def log_chirp(c: Chirp, fs_hz: float) -> np.ndarray:
    """Samples of the chirp at ``fs_hz``: A·w(t)·sin(φ(t)), φ the exponential sweep phase."""
    c.check(fs_hz)
    n = int(round(c.duration_s * fs_hz))
    t = np.arange(n) / fs_hz
    k = math.log(c.f1_hz / c.f0_hz) / c.duration_s
    phase = 2 * math.pi * c.f0_hz * (np.expm1(k * t)) / k
    one = c.amplitude * np.sin(phase) * fade(n, int(round(c.fade_s * fs_hz)))
    return np.tile(one, c.periods)


def fade(n: int, m: int) -> np.ndarray:
    """Window of length n with raised-cosine ramps of m samples at both ends."""
    w = np.ones(n)
    if m > 0:
        ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(m) / m)
        w[:m], w[n - m:] = ramp, ramp[::-1]
    return w


def inst_freq_hz(c: Chirp, t_s: np.ndarray) -> np.ndarray:
    """Instantaneous frequency of the sweep at time t within one period."""
    k = math.log(c.f1_hz / c.f0_hz) / c.duration_s
    return c.f0_hz * np.exp(k * np.mod(t_s, c.duration_s))
