"""Servo settings: the one definition (validated scalars), its array form for vectorised search, the
gain names, their bounds and the one tolerance by which two setting sets are the same.

    Gains(kpp=48.0, kvp=10.0, kvi=1000.0)     # crosses every boundary (TOML, Zenoh, MCAP, SQLite)
    Gains(kpp=48.0, kvp=10.0, kvi=1000.0, vel_ff=1.0, acc_ff=0.005,
          filters=(Notch(freq_hz=61.0, bandwidth_hz=20.0, depth_db=-20.0),))
    GainArray(kpp=1.0, kvp=kvp_grid, kvi=kvi_grid)   # a population for the model's numpy calls

Besides the three feedback gains (``GAIN_NAMES``) a setting set carries the feedforward
(``FF_NAMES``, all 0 = off) and up to ``MAX_FILTERS`` current-setpoint filters (``filters``, empty
= off); equations in ``docs/model.md``. Both types expose ``arrays()`` (the three gains as arrays
with a trailing frequency axis), ``filters`` and the feedforward fields, which is all
:mod:`machdr.shared.model` needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal, Mapping, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, model_serializer

GAIN_NAMES = ("kpp", "kvp", "kvi")
FF_NAMES = ("vel_ff", "acc_ff", "vis_ff", "coulomb_ff", "ff_time_s")
SETTING_NAMES = GAIN_NAMES + FF_NAMES      # every scalar setting
UNITS = {"kpp": "1/s", "kvp": "A·s/rad", "kvi": "A/rad", "vel_ff": "", "acc_ff": "A·s²/rad",
         "vis_ff": "A·s/rad", "coulomb_ff": "A", "ff_time_s": "s"}
MAX_FILTERS = 4

# Two gain sets are the same when every gain agrees to this relative tolerance: a control keeps
# about 7 significant digits (LinuxCNC's halcmd prints 7, a float32 parameter holds 7), so a
# written value read back, or sent through JSON and back, agrees to well within it.
SAME_REL = 1e-6

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
_FROZEN = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Notch(BaseModel):
    """Current-setpoint notch (s² + 2ζz·ωn·s + ωn²)/(s² + 2ζp·ωn·s + ωn²), ωn = 2π·freq_hz,
    ζp = bandwidth_hz/(2·freq_hz), ζz = ζp·10^(depth_db/20)."""

    model_config = _FROZEN
    type: Literal["notch"] = "notch"
    freq_hz: Pos = Field(description="centre frequency, Hz")
    bandwidth_hz: Pos = Field(description="-3 dB width of the notch's pole pair, Hz")
    depth_db: Annotated[float, Field(le=0, ge=-120, allow_inf_nan=False)] = Field(
        description="gain at freq_hz, dB (<= 0)")

    def sections(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(num, den) ascending coefficients in s, normalised by ωn² (so the DC gain is 1)."""
        wn = 2 * math.pi * self.freq_hz
        zp = self.bandwidth_hz / (2 * self.freq_hz)
        zz = zp * 10 ** (self.depth_db / 20)
        return (1.0, 2 * zz / wn, 1 / wn**2), (1.0, 2 * zp / wn, 1 / wn**2)


class Lowpass(BaseModel):
    """Second-order current-setpoint lowpass ωn²/(s² + 2ζ·ωn·s + ωn²), ωn = 2π·freq_hz."""

    model_config = _FROZEN
    type: Literal["lowpass"] = "lowpass"
    freq_hz: Pos = Field(description="natural frequency, Hz")
    damping: Pos = Field(description="damping ratio ζ")

    def sections(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        wn = 2 * math.pi * self.freq_hz
        return (1.0, 0.0, 0.0), (1.0, 2 * self.damping / wn, 1 / wn**2)


Filter = Annotated[Union[Notch, Lowpass], Field(discriminator="type")]
_FILTER = TypeAdapter(Filter)


class Gains(BaseModel):
    """Servo settings of one axis: P position / PI velocity gains, feedforward and current-setpoint
    filters (validated, immutable). Every new setting defaults to off."""

    model_config = _FROZEN
    kpp: Pos = Field(description="position gain, 1/s")
    kvp: Pos = Field(description="velocity proportional gain, A/(rad/s)")
    kvi: NonNeg = Field(description="velocity integral gain, A/rad")
    vel_ff: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = Field(
        0.0, description="velocity feedforward, fraction of the reference speed (0-1)")
    acc_ff: NonNeg = Field(0.0, description="acceleration feedforward, A/(rad/s²)")
    vis_ff: NonNeg = Field(0.0, description="viscous-friction feedforward, A/(rad/s)")
    coulomb_ff: NonNeg = Field(0.0, description="Coulomb-friction feedforward, A")
    ff_time_s: NonNeg = Field(0.0, description="feedforward smoothing time constant, s")
    filters: tuple[Filter, ...] = Field((), max_length=MAX_FILTERS,
                                        description="current-setpoint filters in series")

    @model_serializer(mode="wrap")
    def _without_defaults(self, handler):
        """Serialised (model_dump, JSON: Zenoh, MCAP, SQLite, memory files) without the settings
        that are off, so a three-gain set keeps exactly its old shape and bytes."""
        out = handler(self)
        if isinstance(out, dict):
            for n in FF_NAMES:
                if getattr(self, n) == 0:
                    out.pop(n, None)
            if not self.filters:
                out.pop("filters", None)
        return out

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return tuple(np.asarray(getattr(self, n), dtype=float)[..., None] for n in GAIN_NAMES)

    @property
    def feedback_only(self) -> bool:
        """No feedforward and no filter: the paper's three-gain controller."""
        return not self.filters and all(getattr(self, n) == 0 for n in FF_NAMES)

    def as_dict(self) -> dict:
        """The three gains, plus every setting that is not at its default (filters as a list of
        objects as in the machine file). With everything else off this is exactly the old
        three-key dict (audit log, log lines); ``Gains(**as_dict())`` gives the same settings."""
        out: dict = {n: float(getattr(self, n)) for n in GAIN_NAMES}
        out.update({n: float(getattr(self, n)) for n in FF_NAMES if getattr(self, n) != 0})
        if self.filters:
            out["filters"] = [f.model_dump() for f in self.filters]
        return out

    def same(self, other: "Gains | Mapping | None", rel: float = SAME_REL) -> bool:
        """Every setting equal to ``other``'s within ``rel`` (see :data:`SAME_REL`)."""
        return same(self, other, rel)

    def update(self, **kw) -> "Gains":
        """A copy with some settings replaced (validated)."""
        return Gains(**{**self.as_dict(), **kw})

    def without_ff(self) -> "Gains":
        """The feedback controller alone: every feedforward off, the filters (which are in the
        feedback loops) kept. How the position loop is captured (docs/capture.md)."""
        return self.update(**{n: 0.0 for n in FF_NAMES})

    def array(self) -> "GainArray":
        return GainArray(self.kpp, self.kvp, self.kvi, **self.extras())

    def extras(self) -> dict:
        """The settings beyond the three gains, as keyword arguments."""
        return {**{n: float(getattr(self, n)) for n in FF_NAMES}, "filters": self.filters}


@dataclass(frozen=True)
class GainArray:
    """Gains as arrays (a population of candidates, broadcast together); not validated. The
    feedforward may be arrays too; the filters are one tuple for the whole population."""

    kpp: np.ndarray | float
    kvp: np.ndarray | float
    kvi: np.ndarray | float
    vel_ff: np.ndarray | float = 0.0
    acc_ff: np.ndarray | float = 0.0
    vis_ff: np.ndarray | float = 0.0
    coulomb_ff: np.ndarray | float = 0.0
    ff_time_s: np.ndarray | float = 0.0
    filters: tuple = ()

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return tuple(np.asarray(v, dtype=float)[..., None] for v in (self.kpp, self.kvp, self.kvi))

    def at(self, i) -> Gains:
        """Candidate ``i`` as validated settings."""
        names = SETTING_NAMES
        b = np.broadcast_arrays(*(np.asarray(getattr(self, n), dtype=float) for n in names))
        return Gains(**{n: float(a[i]) for n, a in zip(names, b)}, filters=self.filters)


def _get(g, name: str):
    if isinstance(g, Mapping):
        v = g[name] if name in g or name not in _DEFAULTS else _DEFAULTS[name]
    else:
        v = getattr(g, name)
    return v if name == "filters" else float(v)


_DEFAULTS = {**{n: 0.0 for n in FF_NAMES}, "filters": ()}


def _filters(g) -> tuple:
    """The filters of ``g`` as validated objects (a mapping's may be dicts)."""
    fs = _get(g, "filters")
    return tuple(f if isinstance(f, BaseModel) else _FILTER.validate_python(f) for f in fs)


def _filters_same(a, b, rel: float) -> bool:
    fa, fb = _filters(a), _filters(b)
    if len(fa) != len(fb):
        return False
    for x, y in zip(fa, fb):
        if x.type != y.type:
            return False
        for k in type(x).model_fields:
            if k != "type" and not math.isclose(getattr(x, k), getattr(y, k), rel_tol=rel,
                                                abs_tol=1e-12):
                return False
    return True


def same(a, b, rel: float = SAME_REL, names=SETTING_NAMES) -> bool:
    """Two setting sets (Gains or mappings) equal within ``rel`` on ``names`` (a mapping without
    a feedforward key or ``filters`` has it off) and, when ``names`` is every scalar setting, on
    the filters too; False if either is missing."""
    if a is None or b is None:
        return False
    try:
        if not all(math.isclose(_get(a, n), _get(b, n), rel_tol=rel, abs_tol=1e-12) for n in names):
            return False
        return _filters_same(a, b, rel) if tuple(names) == SETTING_NAMES else True
    except (KeyError, TypeError, ValueError, AttributeError):
        return False




def bounds(axis, gain_range: tuple[float, float]) -> dict[str, tuple[float, float]]:
    """Allowed (low, high) per feedback gain of a machine-file axis: its ``[bounds]`` where given,
    else ``gain_range`` × the file's gains. The tuner searches inside it and the agent checks it
    with the machine's ``tuning.gain_range``; the simulated control accepts a wider range of its
    own. The feedforward and filters have absolute bounds: :func:`ff_bounds`, :func:`filter_reasons`."""
    lo, hi = gain_range
    out = {}
    for n in GAIN_NAMES:
        given = getattr(axis.bounds, n)
        ref = float(getattr(axis.gains, n))
        out[n] = (float(given[0]), float(given[1])) if given is not None else (lo * ref, hi * ref)
    return out


def ff_bounds(axis) -> dict[str, tuple[float, float]]:
    """Allowed (low, high) per feedforward setting: the axis's ``[bounds]`` where given, else
    (``docs/machine.md``) vel_ff [0, 1], ff_time_s [0, 0.05] s, acc_ff [0, 2·Je/kt],
    vis_ff [0, 2·Be/kt] (Je = Jm + Mt·R², Be = Bm + Ct·R² of the file's plant: twice the ideal
    feedforward), coulomb_ff [0, 0.2·current_limit_a] (without a current limit [0, 2·Fc·R/kt],
    Fc the file's Coulomb friction on the table, or on the motor of a rotary axis)."""
    p, kt, r = axis.plant, float(axis.kt), float(axis.r_m_rad)
    lin = axis.kind == "linear"
    je = p.jm + (p.mt * r * r if lin else 0.0)
    be = p.bm + (p.ct * r * r if lin else 0.0)
    fc = axis.realism.coulomb_friction * (r if lin else 1.0)
    coulomb = 0.2 * axis.current_limit_a if axis.current_limit_a else 2 * fc / kt
    default = {"vel_ff": (0.0, 1.0), "acc_ff": (0.0, 2 * je / kt), "vis_ff": (0.0, 2 * be / kt),
               "coulomb_ff": (0.0, coulomb), "ff_time_s": (0.0, 0.05)}
    out = {}
    for n in FF_NAMES:
        given = getattr(axis.bounds, n)
        out[n] = (float(given[0]), float(given[1])) if given is not None else default[n]
    return out


def filter_freq_bounds(axis, sample_rate_hz: float | None) -> tuple[float, float]:
    """Allowed filter frequency: the axis's ``bounds.filter_freq_hz``, at most 0.45 × Nyquist
    where the sample rate is known (a discretised filter near Nyquist is no longer the model's)."""
    lo, hi = axis.bounds.filter_freq_hz or (10.0, math.inf)
    if sample_rate_hz:
        hi = min(hi, 0.45 * sample_rate_hz / 2)
    return float(lo), float(hi)


def filter_reasons(axis, filters, sample_rate_hz: float | None) -> list[str]:
    """Why ``filters`` may not be written on ``axis`` (empty: they may), one line each."""
    b = axis.bounds
    if len(filters) > b.max_filters:
        return [f"filters: {len(filters)} filters, at most {b.max_filters} allowed"]
    flo, fhi = filter_freq_bounds(axis, sample_rate_hz)
    out = []
    for i, f in enumerate(filters):
        tag = f"filters[{i}] ({f.type})"
        limits = {"freq_hz": (flo, fhi)}
        if f.type == "notch":
            bw = b.notch_bandwidth_hz or (0.05 * f.freq_hz, 2.0 * f.freq_hz)
            limits.update(bandwidth_hz=bw, depth_db=b.notch_depth_db)
        else:
            limits.update(damping=b.lowpass_damping)
        for k, (lo, hi) in limits.items():
            v = float(getattr(f, k))
            if not lo <= v <= hi:
                out.append(f"{tag}.{k} = {v:g} is outside [{lo:g}, {hi:g}]")
    return out


def setting_reasons(axis, gains, sample_rate_hz: float | None = None) -> list[str]:
    """Why the feedforward and filters of ``gains`` may not be written (empty: they may)."""
    out = []
    for n, (lo, hi) in ff_bounds(axis).items():
        v = float(getattr(gains, n, 0.0))
        if not math.isfinite(v) or not lo <= v <= hi:
            out.append(f"{n} = {v:g} is outside [{lo:g}, {hi:g}]")
    return out + filter_reasons(axis, tuple(getattr(gains, "filters", ())), sample_rate_hz)


def check(axis, gains, gain_range: tuple[float, float],
          sample_rate_hz: float | None = None) -> Gains:
    """``gains`` as validated :class:`Gains` inside :func:`bounds`, :func:`ff_bounds` and the
    filter bounds (what a control accepts), or GainError naming the offending value (then nothing
    may be written)."""
    from .errors import GainError
    allowed = bounds(axis, gain_range)
    out = {}
    for n in GAIN_NAMES:
        try:
            v = float(getattr(gains, n))
        except (AttributeError, TypeError, ValueError):
            raise GainError(f"gain {n} is missing or not a number") from None
        if not math.isfinite(v) or v < 0 or (v == 0 and n != "kvi"):
            raise GainError(f"{n} = {v!r} must be finite and {'>= 0' if n == 'kvi' else '> 0'}")
        lo, hi = allowed[n]
        if not lo <= v <= hi:
            raise GainError(f"{n} = {v:g} is outside [{lo:g}, {hi:g}]")
        out[n] = v
    try:
        checked = Gains(**out, **{n: float(getattr(gains, n, 0.0)) for n in FF_NAMES},
                        filters=tuple(getattr(gains, "filters", ())))
    except (TypeError, ValueError) as exc:
        raise GainError(f"invalid settings: {_first_error(exc)}") from None
    why = setting_reasons(axis, checked, sample_rate_hz)
    if why:
        raise GainError(why[0] + (f" (and {len(why) - 1} more)" if len(why) > 1 else ""))
    return checked


def _first_error(exc: Exception) -> str:
    errs = getattr(exc, "errors", None)
    if callable(errs):
        e = errs()[0]
        return f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
    return str(exc).splitlines()[0]


def text(g: Gains | Mapping | None) -> str:
    """``kpp/kvp/kvi`` with 4 significant digits, for log lines, then every non-default setting
    (``vel_ff=1``, ``notch 61/20/-20``, ``lowpass 800/0.7``)."""
    if g is None:
        return ""
    out = "/".join(f"{_get(g, n):.4g}" for n in GAIN_NAMES)
    extra = [f"{n}={_get(g, n):.4g}" for n in FF_NAMES if _get(g, n) != 0]
    if _get(g, "filters"):
        extra.append(filters_text(_filters(g)))
    return out + (" " + " ".join(extra) if extra else "")


def filters_text(filters) -> str:
    """``notch 61/20/-20 lowpass 800/0.7`` (freq/bandwidth/depth, freq/damping); ``none``."""
    return " ".join(f"notch {f.freq_hz:.4g}/{f.bandwidth_hz:.4g}/{f.depth_db:.4g}"
                    if f.type == "notch" else f"lowpass {f.freq_hz:.4g}/{f.damping:.4g}"
                    for f in filters) or "none"
