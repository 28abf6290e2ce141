"""Servo gains: the one definition (validated scalars), its array form for vectorised search, the
gain names, their bounds and the one tolerance by which two gain sets are the same.

    Gains(kpp=48.0, kvp=10.0, kvi=1000.0)     # crosses every boundary (TOML, Zenoh, MCAP, SQLite)
    GainArray(kpp=1.0, kvp=kvp_grid, kvi=kvi_grid)   # a population for the model's numpy calls

Both expose ``arrays()`` (three arrays with a trailing frequency axis), which is all
:mod:`machdr.shared.model` needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

GAIN_NAMES = ("kpp", "kvp", "kvi")
UNITS = {"kpp": "1/s", "kvp": "A·s/rad", "kvi": "A/rad"}

# Two gain sets are the same when every gain agrees to this relative tolerance: a control keeps
# about 7 significant digits (LinuxCNC's halcmd prints 7, a float32 parameter holds 7), so a
# written value read back, or sent through JSON and back, agrees to well within it.
SAME_REL = 1e-6

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class Gains(BaseModel):
    """Cascade gains: P position loop, PI velocity loop (validated, immutable)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    kpp: Pos = Field(description="position gain, 1/s")
    kvp: Pos = Field(description="velocity proportional gain, A/(rad/s)")
    kvi: NonNeg = Field(description="velocity integral gain, A/rad")

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return tuple(np.asarray(getattr(self, n), dtype=float)[..., None] for n in GAIN_NAMES)

    def as_dict(self) -> dict[str, float]:
        return {n: float(getattr(self, n)) for n in GAIN_NAMES}

    def same(self, other: "Gains | Mapping | None", rel: float = SAME_REL) -> bool:
        """Every gain equal to ``other``'s within ``rel`` (see :data:`SAME_REL`)."""
        return same(self, other, rel)

    def update(self, **kw: float) -> "Gains":
        """A copy with some gains replaced (validated)."""
        return Gains(**{**self.as_dict(), **kw})

    def array(self) -> "GainArray":
        return GainArray(self.kpp, self.kvp, self.kvi)


@dataclass(frozen=True)
class GainArray:
    """Gains as arrays (a population of candidates, broadcast together); not validated."""

    kpp: np.ndarray | float
    kvp: np.ndarray | float
    kvi: np.ndarray | float

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return tuple(np.asarray(v, dtype=float)[..., None] for v in (self.kpp, self.kvp, self.kvi))

    def at(self, i) -> Gains:
        """Candidate ``i`` as validated gains."""
        b = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (self.kpp, self.kvp, self.kvi)))
        return Gains(**{n: float(a[i]) for n, a in zip(GAIN_NAMES, b)})


def _get(g, name: str) -> float:
    return float(g[name] if isinstance(g, Mapping) else getattr(g, name))


def same(a, b, rel: float = SAME_REL, names=GAIN_NAMES) -> bool:
    """Two gain sets (Gains or mappings) equal within ``rel`` on ``names``; False if either is
    missing."""
    if a is None or b is None:
        return False
    try:
        return all(math.isclose(_get(a, n), _get(b, n), rel_tol=rel, abs_tol=1e-12) for n in names)
    except (KeyError, TypeError, ValueError, AttributeError):
        return False


def bounds(axis, gain_range: tuple[float, float]) -> dict[str, tuple[float, float]]:
    """Allowed (low, high) per gain of a machine-file axis: its ``[bounds]`` where given, else
    ``gain_range`` × the file's gains. The tuner searches inside it and the agent checks it with
    the machine's ``tuning.gain_range``; the simulated control accepts a wider range of its own."""
    lo, hi = gain_range
    out = {}
    for n in GAIN_NAMES:
        given = getattr(axis.bounds, n)
        ref = float(getattr(axis.gains, n))
        out[n] = (float(given[0]), float(given[1])) if given is not None else (lo * ref, hi * ref)
    return out


def check(axis, gains, gain_range: tuple[float, float]) -> Gains:
    """``gains`` as validated :class:`Gains` inside :func:`bounds` (what a control accepts), or
    GainError naming the offending value (then nothing may be written)."""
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
    return Gains(**out)


def text(g: Gains | Mapping | None) -> str:
    """``kpp/kvp/kvi`` with 4 significant digits, for log lines."""
    return "" if g is None else "/".join(f"{_get(g, n):.4g}" for n in GAIN_NAMES)
