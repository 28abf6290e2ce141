"""What the linear model predicts of an excitation before it runs: the time series of a command
(position, current, following error), a chirp's extremes, and the largest amplitude that keeps
them under the auto targets (docs/capture.md, "Safety")."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from machdr.shared import model
from machdr.shared.chirp import Chirp, log_chirp
from machdr.shared.errors import ConfigError
from machdr.shared.gains import Gains
from machdr.shared.machine import Axis
from machdr.shared.messages import Prediction

from .config import SafetyLimits


def predict_series(axis: Axis, gains: Gains, loop: str, command: np.ndarray,
                   fs_hz: float) -> dict[str, np.ndarray]:
    """Linear-model time series of a command: position relative to start, current, following error.

    Velocity loop (position loop open): speed = T_v·u, position = R·∫T_v·T_x·u, current =
    T_v·Q/(N·kt)·u, following error = R·∫(1 - T_v·T_x)·u. Position loop: position = T_p·u,
    current = T_p·s·Q/(R·T_x·N·kt)·u, following error = (1 - T_p)·u. Zero-padded by 1 s so the
    response settles without wrapping.
    """
    n = command.size
    nfft = 1 << int(math.ceil(math.log2(n + int(fs_hz) + 1)))
    U = np.fft.rfft(command, nfft)
    w = 2 * math.pi * np.fft.rfftfreq(nfft, 1 / fs_hz)
    w[0] = 1e-6  # the responses are finite at DC; avoid 0/0 in the model's 1/s terms
    d, g = model.Drive.from_axis(axis), gains
    s = 1j * w
    nn, q, tx = (np.broadcast_to(a, w.shape) for a in model.mechanics(d, s))
    r = axis.r_m_rad
    inv = lambda H: np.fft.irfft(H * U, nfft)[:n + int(fs_hz)]  # noqa: E731
    if loop == "velocity":
        tv = model.velocity_closed(d, g, w)
        pos = r * np.cumsum(inv(tv * tx)) / fs_hz
        cur = inv(tv * q / (nn * axis.kt))
        fe = r * np.cumsum(inv(1 - tv * tx)) / fs_hz
    elif loop == "position":
        tp = model.tracking(d, g, w)       # position_closed when the feedforward is off
        pos = inv(tp)
        cur = inv(tp * s * q / (r * tx * nn * axis.kt))
        fe = inv(1 - tp)
    else:
        raise ConfigError(f"unknown loop {loop!r}", hint="use velocity, position or both")
    return {"position": pos, "current_a": cur, "following_error": fe}


def predict(axis: Axis, gains: Gains, loop: str, chirp: Chirp, fs_hz: float) -> Prediction:
    p = predict_series(axis, gains, loop, log_chirp(chirp, fs_hz), fs_hz)
    return Prediction(loop=loop, excursion_min=float(min(p["position"].min(), 0.0)),
                      excursion_max=float(max(p["position"].max(), 0.0)),
                      peak_current_a=float(np.max(np.abs(p["current_a"]))),
                      peak_following_error=float(np.max(np.abs(p["following_error"]))),
                      duration_s=chirp.duration_s * chirp.periods)


def auto_amplitude(axis: Axis, gains: Gains, loop: str, chirp: Chirp, fs_hz: float,
                   limits: SafetyLimits) -> float:
    """The largest amplitude keeping the predicted excursion, peak current and following error
    under the ``auto_*`` targets (linear model: everything scales with the amplitude)."""
    unit = predict(axis, gains, loop, replace(chirp, amplitude=1.0), fs_hz)
    exc_cap = (limits.auto_excursion_mm * 1e-3 if axis.kind == "linear"
               else math.radians(limits.auto_excursion_deg))
    caps = [exc_cap / max(abs(unit.excursion_min), abs(unit.excursion_max), 1e-300)]
    if axis.current_limit_a:
        caps.append(limits.auto_current_fraction * axis.current_limit_a
                    / max(unit.peak_current_a, 1e-300))
    if axis.max_following_error_si:
        caps.append(0.5 * limits.following_error_fraction * axis.max_following_error_si
                    / max(unit.peak_following_error, 1e-300))
    return two_digits_down(min(caps))


def two_digits_down(x: float) -> float:
    """``x`` > 0 rounded down to two significant digits (an amplitude or speed to state)."""
    mant = 10 ** math.floor(math.log10(x))
    return math.floor(x / mant * 10) / 10 * mant
