"""FRF estimation from a recorded excitation: H1 estimator with coherence on a log grid.

Welch-style: Hann-windowed segments with 50 % overlap give per-bin auto and cross spectra, which
are then summed over log-spaced bands, so every grid point averages over segments *and* bins
(more averaging at high frequency, where a log sweep spends little time per bin).

    H1 = S_uy / S_uu,    γ² = |S_uy|² / (S_uu · S_yy)

H1 is unbiased by output noise; γ² near 1 means the output is explained linearly by the input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ModelError

SUB_BANDS = 3   # model-side averaging nodes per band (FRF.nodes_hz, FRF.node_w)


@dataclass(frozen=True)
class FRF:
    """A measured frequency response: ``h`` complex (output/input), ``coherence`` in [0, 1]."""

    freq_hz: np.ndarray
    h: np.ndarray
    coherence: np.ndarray
    # How each band averaged its bins: (F, K) sub-band centroids (Hz) and input-power weights
    # (rows sum to 1). A model compared with h must be averaged the same way,
    # or a band wider than a lightly damped resonance biases its damping upwards.
    nodes_hz: np.ndarray | None = None
    node_w: np.ndarray | None = None

    @property
    def omega_rad_s(self) -> np.ndarray:
        return 2 * math.pi * self.freq_hz

    @property
    def mag_db(self) -> np.ndarray:
        return 20 * np.log10(np.abs(self.h))

    @property
    def phase_deg(self) -> np.ndarray:
        return np.degrees(np.unwrap(np.angle(self.h)))

    def select(self, mask: np.ndarray) -> "FRF":
        sub = lambda a: None if a is None else a[mask]  # noqa: E731
        return FRF(self.freq_hz[mask], self.h[mask], self.coherence[mask],
                   sub(self.nodes_hz), sub(self.node_w))


def spectra(u: np.ndarray, y: np.ndarray, nseg: int) -> tuple[np.ndarray, ...]:
    """Per-bin S_uu, S_yy, S_uy summed over Hann-windowed, 50 %-overlapping, detrended segments."""
    step = max(nseg // 2, 1)
    starts = range(0, u.size - nseg + 1, step)
    win = np.hanning(nseg)
    suu = syy = 0.0
    suy = 0.0j
    for i in starts:
        us, ys = u[i:i + nseg], y[i:i + nseg]
        U = np.fft.rfft((us - us.mean()) * win)
        Y = np.fft.rfft((ys - ys.mean()) * win)
        suu = suu + np.abs(U) ** 2
        syy = syy + np.abs(Y) ** 2
        suy = suy + np.conj(U) * Y
    return np.asarray(suu), np.asarray(syy), np.asarray(suy)


def sweep_spectra(u: np.ndarray, y: np.ndarray, periods: int = 1) -> tuple[np.ndarray, ...]:
    """Per-bin S_uu, S_yy, S_uy of a transient-complete or periodic sweep, without a window,
    and the bins' record length.

    A chirp with fade in/out that starts and ends at rest needs no window: the DFT of the whole
    record (or of each period, summed) is exact, so the band edges carry no leakage bias (a Hann
    window over a sweep weights its first and last frequencies by almost nothing).
    """
    n = u.size // periods
    suu = syy = 0.0
    suy = 0.0j
    for i in range(periods):
        us, ys = u[i * n:(i + 1) * n], y[i * n:(i + 1) * n]
        U, Y = np.fft.rfft(us - us.mean()), np.fft.rfft(ys - ys.mean())
        suu, syy, suy = suu + np.abs(U) ** 2, syy + np.abs(Y) ** 2, suy + np.conj(U) * Y
    return np.asarray(suu), np.asarray(syy), np.asarray(suy), n


def sweep_h1(u, y, fs_hz: float, freq_hz: np.ndarray, periods: int = 1) -> FRF:
    """H1 of a recorded sweep (:func:`sweep_spectra`) summed over log bands on ``freq_hz``."""
    suu, syy, suy, n = sweep_spectra(np.asarray(u, float), np.asarray(y, float), periods)
    return band_average(np.fft.rfftfreq(n, 1.0 / fs_hz), suu, syy, suy, np.asarray(freq_hz, float))


def fit_band_hz(f0_hz: float, f1_hz: float | None, fs_hz: float) -> tuple[float, float]:
    """The band a model may be compared with a sweep in: inside it by 20 % and below fs/15.

    Above fs/15 the sample-and-hold droop (sinc(ωTs/2) > 0.06 dB), which the continuous model
    does not have, starts to show; below that the delay_s (which includes Ts/2) is exact enough.
    """
    top = min((f1_hz or 0.4 * fs_hz) / 1.2, fs_hz / 15)
    return 1.2 * f0_hz, top


def h1(u, y, fs_hz: float, freq_hz: np.ndarray | None = None, *, segment_s: float | None = None,
       fmin_hz: float = 1.0, fmax_hz: float | None = None, points: int = 200) -> FRF:
    """H1 estimate of y/u on a log grid (``freq_hz``, or ``points`` from fmin to fmax).

    Parameters
    ----------
    u, y : input and output series sampled at ``fs_hz`` (same length, SI units).
    segment_s : Welch segment length, s; default max(4/fmin, 1 s), capped at the record.
    Returns only grid points whose band holds at least one FFT bin with input power.
    """
    u, y = np.asarray(u, float), np.asarray(y, float)
    if u.shape != y.shape or u.ndim != 1 or u.size < 16:
        raise ModelError("FRF input and output must be 1-D series of equal length (>= 16 samples)")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ModelError("FRF input or output contains NaN or inf",
                         hint="the capture is corrupt or was clipped; re-record it")
    seg_s = segment_s or max(4.0 / fmin_hz, 1.0)
    nseg = int(min(u.size, round(seg_s * fs_hz)))
    suu, syy, suy = spectra(u, y, nseg)
    fb = np.fft.rfftfreq(nseg, 1.0 / fs_hz)
    if freq_hz is None:
        freq_hz = np.geomspace(fmin_hz, fmax_hz or 0.4 * fs_hz, points)
    return band_average(fb, suu, syy, suy, np.asarray(freq_hz, float))


def band_average(fb, suu, syy, suy, grid_hz) -> FRF:
    """Sum spectra over bands centred (geometrically) on the grid; empty bands are dropped."""
    edges = np.sqrt(grid_hz[:-1] * grid_hz[1:])
    lo = np.concatenate([[grid_hz[0] ** 2 / edges[0]], edges]) if grid_hz.size > 1 else grid_hz * 0.98
    hi = np.concatenate([edges, [grid_hz[-1] ** 2 / edges[-1]]]) if grid_hz.size > 1 else grid_hz * 1.02
    idx = np.searchsorted(fb, lo), np.searchsorted(fb, hi)
    c_uu, c_yy, c_uy = (np.concatenate([[0], np.cumsum(a)]) for a in (suu, syy, suy))
    band = lambda c: c[idx[1]] - c[idx[0]]  # noqa: E731
    s_uu, s_yy, s_uy = band(c_uu), band(c_yy), band(c_uy)
    ok = (idx[1] > idx[0]) & (s_uu > 1e-30 * max(float(np.max(suu)), 1e-300))
    with np.errstate(divide="ignore", invalid="ignore"):
        h = s_uy / s_uu
        coh = np.abs(s_uy) ** 2 / (s_uu * s_yy)
    coh = np.clip(np.nan_to_num(coh), 0.0, 1.0)
    nodes, w = _sub_bands(fb, suu, c_uu, idx[0][ok], idx[1][ok], grid_hz[ok])
    return FRF(grid_hz[ok], h[ok], coh[ok], nodes, w)


def _sub_bands(fb, suu, c_w, i0, i1, centre_hz, k: int = SUB_BANDS
               ) -> tuple[np.ndarray, np.ndarray]:
    """Each band's bins split in ``k`` runs: S_uu-weighted centroid and share of S_uu of each.

    H1 of a band is Σ S_uu·H / Σ S_uu over its bins; Σ_j w_j·H(f_j) over the runs reproduces that
    for any smooth H to second order in the run width (a band of fewer bins than runs has empty
    runs of weight 0). ``c_w``: the cumulative S_uu band_average already summed.
    """
    c_wf = np.concatenate([[0.0], np.cumsum(suu * fb)])
    j = np.arange(k + 1)
    edges = i0[:, None] + ((i1 - i0)[:, None] * j) // k        # (F, k+1) bin indices
    w = c_w[edges[:, 1:]] - c_w[edges[:, :-1]]
    wf = c_wf[edges[:, 1:]] - c_wf[edges[:, :-1]]
    with np.errstate(divide="ignore", invalid="ignore"):
        nodes = np.where(w > 0, wf / w, centre_hz[:, None])
        w = w / np.sum(w, axis=1, keepdims=True)
    return nodes, np.nan_to_num(w)


def sine_ratio(u: np.ndarray, y: np.ndarray, omega_rad_s: float, fs_hz: float) -> complex:
    """y/u at one frequency: both fitted by least squares to a + b·cos ωt + c·sin ωt over the
    samples (exact for a steady sine over any length, whole periods or not; the offset and any
    harmonics, such as friction's, fall out), then the ratio of their complex amplitudes."""
    t = np.arange(len(u)) / fs_hz
    basis = np.column_stack([np.ones_like(t), np.cos(omega_rad_s * t), np.sin(omega_rad_s * t)])
    (_, cu, su), (_, cy, sy) = (np.linalg.lstsq(basis, np.asarray(v, float), rcond=None)[0]
                                for v in (u, y))
    zu, zy = complex(cu, -su), complex(cy, -sy)      # b·cos + c·sin = Re((b − jc)·e^(jωt))
    if abs(zu) == 0:
        raise ModelError("the reference has no component at the test frequency",
                         hint="run a sine of non-zero amplitude")
    return zy / zu
