"""The report's figures as PNG bytes: Bode with coherence (paper Fig. 7), closed position loop
before/after (Fig. 8), circular test before/after (Fig. 13).

Inputs are SI (frequencies in Hz on the FRF grids, complex responses, positions in m); dB,
degrees and µm appear only on the axes. Figures are drawn on matplotlib's Agg canvas directly
(``Figure`` + ``FigureCanvasAgg``, never pyplot): no display is needed, no global backend
state is touched, and the daemon's worker threads can draw at the same time.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import LogLocator, NullFormatter

DPI = 100
MEASURED = "#1f4e9c"     # measured data: solid blue (the paper's solid line)
MODEL = "#d62728"        # identified model: dashed red (the paper's dotted line)
BEFORE, AFTER = "#7f7f7f", "#1a9641"
LOOP_TITLE = {"velocity": "velocity loop θ'/ω_cmd", "position": "position loop x/x_ref",
              "position-rotary": "position loop θ/θ_ref"}


@dataclass(frozen=True)
class Curve:
    """One frequency response on a grid: ``h`` complex, optional coherence γ² (measured)."""

    label: str
    freq_hz: np.ndarray
    h: np.ndarray
    coherence: np.ndarray | None = None
    style: str = "measured"          # "measured" or "model"
    color: str | None = None


def png(fig: Figure) -> bytes:
    """The figure as PNG bytes (no metadata: nothing in the file points anywhere)."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def _db(h: np.ndarray) -> np.ndarray:
    return 20 * np.log10(np.maximum(np.abs(h), 1e-300))


def _deg(h: np.ndarray) -> np.ndarray:
    """Unwrapped phase in degrees, shifted by whole turns so it starts within (-180°, 180°]."""
    p = np.degrees(np.unwrap(np.angle(h)))
    return p - 360.0 * np.round(p[0] / 360.0) if p.size else p


def _draw(ax_mag, ax_ph, c: Curve) -> None:
    model = c.style == "model"
    kw = dict(color=c.color or (MODEL if model else MEASURED), lw=1.3 if model else 1.1,
              ls="--" if model else "-", label=c.label)
    ax_mag.semilogx(c.freq_hz, _db(c.h), **kw)
    ax_ph.semilogx(c.freq_hz, _deg(c.h), **kw)


def _decorate(ax, ylabel: str) -> None:
    # minor ticks at 2 and 5 per decade only: tick objects are most of the drawing time
    ax.xaxis.set_minor_locator(LogLocator(base=10, subs=(2.0, 5.0)))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.grid(True, which="major", lw=0.5, alpha=0.6)
    ax.grid(True, which="minor", axis="x", lw=0.3, alpha=0.35)
    ax.set_ylabel(ylabel)


def bode(axis: str, loops: dict[str, list[Curve]], kind: str = "linear") -> bytes:
    """Fig. 7: per loop (columns) magnitude, phase and coherence of measured vs model curves."""
    names = [lp for lp in ("velocity", "position") if lp in loops]
    fig = Figure(figsize=(5.2 * max(len(names), 1), 6.0))
    gs = fig.add_gridspec(3, max(len(names), 1), height_ratios=[3, 2.2, 1.2], hspace=0.12)
    for j, loop in enumerate(names):
        mag = fig.add_subplot(gs[0, j])
        ph = fig.add_subplot(gs[1, j], sharex=mag)
        coh = fig.add_subplot(gs[2, j], sharex=mag)
        for c in loops[loop]:
            _draw(mag, ph, c)
            if c.coherence is not None:
                coh.semilogx(c.freq_hz, c.coherence, color=c.color or MEASURED, lw=1.0)
        key = "position-rotary" if loop == "position" and kind == "rotary" else loop
        mag.set_title(f"{axis}: {LOOP_TITLE[key]}", fontsize=10)
        _decorate(mag, "magnitude [dB]")
        _decorate(ph, "phase [°]")
        _decorate(coh, "coherence γ²")
        coh.set_ylim(0, 1.05)
        coh.set_xlabel("frequency [Hz]")
        for a in (mag, ph):
            a.tick_params(labelbottom=False)
        mag.legend(fontsize=8, loc="lower left")
    fig.subplots_adjust(left=0.09, right=0.98, top=0.94, bottom=0.09, wspace=0.25)
    return png(fig)


def closed_position(axis: str, curves: list[Curve], bw_hz: dict[str, float | None]) -> bytes:
    """Fig. 8: the closed position loop before vs after tuning (model and measured), with the
    -3 dB line and each design's bandwidth marked."""
    fig = Figure(figsize=(6.4, 4.6))
    gs = fig.add_gridspec(2, 1, height_ratios=[3, 2], hspace=0.1)
    mag = fig.add_subplot(gs[0])
    ph = fig.add_subplot(gs[1], sharex=mag)
    for c in curves:
        _draw(mag, ph, c)
    mag.axhline(-3.0, color="k", lw=0.7, ls=":", label="−3 dB")
    for label, f in bw_hz.items():
        if f:
            col = AFTER if label == "after" else BEFORE
            for a in (mag, ph):
                a.axvline(f, color=col, lw=0.8, ls=":")
            mag.annotate(f"{label}: {f:.2f} Hz", (f, -3.0), xytext=(3, 6 if label == "after" else -14),
                         textcoords="offset points", fontsize=8, color=col)
    mag.set_title(f"{axis}: closed position loop before vs after tuning", fontsize=10)
    lo = min(-30.0, float(np.nanmin([_db(c.h).min() for c in curves])) if curves else -30.0)
    mag.set_ylim(max(lo, -60.0), 10.0)
    _decorate(mag, "magnitude [dB]")
    _decorate(ph, "phase [°]")
    ph.set_xlabel("frequency [Hz]")
    mag.tick_params(labelbottom=False)
    mag.legend(fontsize=8, loc="lower left")
    fig.subplots_adjust(left=0.12, right=0.97, top=0.93, bottom=0.11)
    return png(fig)


# --- circular test ---------------------------------------------------------------------------

def nice_down(x: float) -> float:
    """The largest 1, 2 or 5 × 10^k not above ``x`` (x > 0)."""
    e = 10 ** math.floor(math.log10(x))
    return next(m * e for m in (5, 2, 1) if m * e <= x)


def magnification(radius_m: float, max_error_m: float, share: float = 0.3) -> float:
    """Error magnification of a circularity plot: the largest error drawn as ``share`` of R."""
    if not max_error_m > 0:
        return 1.0
    return max(nice_down(share * radius_m / max_error_m), 1.0)


def _magnified(xy: np.ndarray, radius_m: float, mag: float) -> np.ndarray:
    """Points (n, 2) about the origin with their radial deviation from R scaled by ``mag``."""
    r = np.hypot(xy[:, 0], xy[:, 1])
    th = np.arctan2(xy[:, 1], xy[:, 0])
    rr = radius_m + mag * (r - radius_m)
    return np.column_stack([rr * np.cos(th), rr * np.sin(th)])


def circles(plane: str, radius_m: float, freq_hz: float, paths: dict[str, np.ndarray],
            errors_um: dict[str, float], mag: float, source: str) -> bytes:
    """Fig. 13, before and after overlaid on one plot: each path's radial error magnified
    ``mag`` × about the commanded circle (points (n, 2) in m about the circle's centre), the
    same magnification for both so that their sizes compare."""
    fig = Figure(figsize=(6.4, 6.0))
    ring_um = nice_down(0.3 * radius_m / mag * 1e6 / 2) if mag > 1 else None
    t = np.linspace(0, 2 * math.pi, 361)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(radius_m * 1e3 * np.cos(t), radius_m * 1e3 * np.sin(t), color="k", lw=0.8, label="command")
    if ring_um:
        for k in (-1, 1):
            rr = (radius_m + k * mag * ring_um * 1e-6) * 1e3
            ax.plot(rr * np.cos(t), rr * np.sin(t), color="k", lw=0.4, ls=":")
    for name, path in paths.items():
        p = _magnified(path, radius_m, mag) * 1e3
        ax.plot(p[:, 0], p[:, 1], color=AFTER if name == "after" else MEASURED,
                lw=1.4 if name == "after" else 1.0, ls="-" if name == "after" else "--",
                label=f"{name} tuning: max |radial error| {errors_um[name]:.2f} µm")
    ax.set_aspect("equal")
    ax.set_xlabel(f"{plane[0]} [mm]")
    ax.set_ylabel(f"{plane[1]} [mm]")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.tick_params(labelsize=8)
    ax.legend(fontsize=7, loc="center")
    ring = f"; dotted rings at ±{ring_um:g} µm" if ring_um else ""
    ax.set_title(f"{plane}: circle R = {radius_m * 1e3:g} mm at {freq_hz:g} Hz ({source})\nradial error "
                 f"magnified ×{mag:g}{ring}", fontsize=8)
    fig.subplots_adjust(left=0.14, right=0.97, top=0.88, bottom=0.11)
    return png(fig)
