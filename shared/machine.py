"""Machine description: a TOML file validated once, typed values for everything downstream.

Display units live in the file (mm, deg, mm/min); everything a component gets from here is SI.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_serializer, model_validator

from .errors import ConfigError
from .gains import MAX_FILTERS, Gains
from .schedule import GainSchedule
from .screw import Screw
from .tomlconfig import Strict, loads, read_text, validate

AXIS_NAMES = ("X", "Y", "Z", "U", "V", "W", "A", "B", "C")
BUILTIN = ("mcu5x",)

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class Plant(Strict):
    """The simulator's truth for one axis, SI units (linear-only fields None on rotary axes)."""

    jm: Pos = Field(description="motor-side inertia, kg·m²")
    bm: NonNeg = Field(description="motor-side viscous damping, N·m·s/rad")
    mt: Pos | None = Field(None, description="table mass, kg")
    ct: NonNeg | None = Field(None, description="table (guideway) damping, N·s/m")
    k: Pos | None = Field(None, description="axial stiffness of screw/nut/bearings, N/m (with "
                          "k_at or screw: its value at the middle of the travel)")
    k_at: list[tuple[float, Pos]] | None = Field(
        None, description="axial stiffness along the travel: support points [[pos_mm, k N/m], ...], "
        "linear between them, constant beyond the ends (docs/model.md)")
    screw: Screw | None = Field(
        None, description="the screw's geometry, from which the loader derives k_at (and k if "
        "omitted); not with k_at (docs/model.md)")
    mt_payload_kg: tuple[NonNeg, NonNeg] | None = Field(
        None, description="payload range [lo, hi] kg a workpiece adds to the table mass mt")

    @model_validator(mode="after")
    def _support_points(self) -> "Plant":
        if self.mt_payload_kg is not None and not self.mt_payload_kg[0] <= self.mt_payload_kg[1]:
            raise ValueError(f"mt_payload_kg must be [lo, hi] with lo <= hi, got {list(self.mt_payload_kg)}")
        if self.screw is not None and self.k_at is not None:
            raise ValueError("plant.k_at and plant.screw both given: give one (support points, or the "
                             "screw's geometry from which k_at is derived)")
        pts = self.k_at
        if pts is None:
            return self
        if len(pts) < 2:
            raise ValueError("k_at needs at least two support points [[pos_mm, k], ...]")
        if any(b[0] <= a[0] for a, b in zip(pts, pts[1:])):
            raise ValueError("k_at positions must increase: [[pos_mm, k], ...] sorted by pos_mm")
        return self

    def k_at_m(self, position_m: float) -> float | None:
        """Axial stiffness (N/m) with the table at ``position_m``: k_at interpolated linearly,
        constant beyond its ends; ``k`` where k_at is not given."""
        if self.k_at is None:
            return self.k
        x_mm = [p[0] for p in self.k_at]
        return float(np.interp(position_m * 1e3, x_mm, [p[1] for p in self.k_at]))

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # with a screw, k_at is derived from it (Axis): a dump keeps the one source, so that it
        # validates again (k_at and screw together are refused)
        d = handler(self)
        if self.screw is not None and isinstance(d, dict):
            d.pop("k_at", None)
        return d


class GainBounds(Strict):
    """Absolute bounds on the settings a tuner may recommend and a driver may write (None: the
    default of :func:`machdr.shared.gains.bounds` / ``ff_bounds`` / ``filter_reasons``)."""

    kpp: tuple[Pos, Pos] | None = None
    kvp: tuple[Pos, Pos] | None = None
    kvi: tuple[NonNeg, NonNeg] | None = None
    vel_ff: tuple[NonNeg, Annotated[float, Field(ge=0, le=1)]] | None = None
    acc_ff: tuple[NonNeg, NonNeg] | None = None
    vis_ff: tuple[NonNeg, NonNeg] | None = None
    coulomb_ff: tuple[NonNeg, NonNeg] | None = None
    ff_time_s: tuple[NonNeg, NonNeg] | None = None
    filter_freq_hz: tuple[Pos, Pos] | None = Field(
        None, description="default [10, inf], and at most 0.45 x Nyquist where fs is known")
    notch_bandwidth_hz: tuple[Pos, Pos] | None = Field(
        None, description="default [0.05, 2] x the notch's freq_hz")
    notch_depth_db: tuple[Annotated[float, Field(ge=-120, le=0)],
                          Annotated[float, Field(ge=-120, le=0)]] = (-40.0, 0.0)
    lowpass_damping: tuple[Pos, Pos] = (0.2, 2.0)
    max_filters: Annotated[int, Field(ge=0, le=MAX_FILTERS)] = MAX_FILTERS

    @model_validator(mode="after")
    def _ordered(self) -> "GainBounds":
        for name in type(self).model_fields:
            b = getattr(self, name)
            if not isinstance(b, tuple):
                continue
            if b is not None and not b[0] <= b[1]:
                raise ValueError(f"{name} bounds must be [low, high] with low <= high, got {list(b)}")
        return self


class Tuning(Strict):
    """Tuning constraints (paper Section 4), configurable per machine and per axis."""

    vel_peak_db: float = 0.0
    vel_gm_db: float = 10.0
    vel_pm_deg: float = 45.0
    pos_peak_db: float = 0.0
    pos_gm_db: float = 15.0
    pos_pm_deg: float = 45.0
    bw_ratio: Pos = Field(3.0, description="BWpos <= BWvel / bw_ratio")
    tracking_peak_db: float = Field(0.5, ge=0, le=6, description="max |T(jw)| of the tracking "
                                    "response with feedforward, dB")
    gain_range: tuple[Pos, Pos] = Field((0.2, 5.0), description="default bounds, x current gain")
    robust_sigma: float = Field(0.0, ge=0, le=5, description="also hold every limit with each "
                                "identified parameter at +-this many standard errors (0: off)")
    schedule: bool = Field(False, description="also design settings scheduled along the travel "
                           "of each linear axis with plant.k_at (docs/tuning.md)")


class Realism(Strict):
    """What a measurement sees on a real drive; each effect can be switched off."""

    enabled: bool = True
    encoder_counts_per_rev: Annotated[int, Field(ge=0)] = 2**20
    scale_resolution_nm: NonNeg = 5.0
    position_noise_nm: NonNeg = 2.0
    speed_noise_rad_s: NonNeg = 0.002
    current_noise_a: NonNeg = 0.01
    coulomb_friction: NonNeg = Field(
        20.0, description="linear: N on the table; rotary: N·m on the motor")
    seed: int = 0


class Axis(Strict):
    """One feed-drive axis as written in the machine file."""

    kind: Literal["linear", "rotary"]
    lead_mm: Pos | None = Field(None, description="ball-screw lead, linear only")
    kt: Pos = Field(description="drive constant, N·m/A")
    current_loop_hz: Pos = 2000.0
    delay_s: NonNeg = 0.0002
    current_limit_a: Pos | None = None
    travel_mm: tuple[float, float] | None = None
    travel_deg: tuple[float, float] | None = None
    max_following_error_mm: Pos | None = None
    max_following_error_deg: Pos | None = None
    plant: Plant
    gains: Gains
    schedule: GainSchedule | None = Field(
        None, description="settings at support points along the travel ([[axes.X.schedule]]: "
        "position_mm and gains), linear between them; the control runs them instead of gains")
    bounds: GainBounds = GainBounds()
    tuning: Tuning | None = None
    realism: Realism = Realism()

    @model_validator(mode="after")
    def _kind_fields(self) -> "Axis":
        lin = self.kind == "linear"
        if self.plant.screw is not None:
            self._derive_k_at()
        table = (self.plant.mt, self.plant.ct, self.plant.k)
        if lin and (self.lead_mm is None or None in table):
            raise ValueError("a linear axis needs lead_mm and plant.mt, plant.ct, plant.k")
        if not lin and (self.lead_mm is not None or any(v is not None for v in table)):
            raise ValueError("a rotary axis takes no lead_mm, plant.mt, plant.ct or plant.k")
        if not lin and (self.travel_mm or self.max_following_error_mm):
            raise ValueError("a rotary axis uses travel_deg / max_following_error_deg, not _mm")
        if lin and (self.travel_deg or self.max_following_error_deg):
            raise ValueError("a linear axis uses travel_mm / max_following_error_mm, not _deg")
        for t in (self.travel_mm, self.travel_deg):
            if t is not None and not t[0] < t[1]:
                raise ValueError(f"travel must be [min, max] with min < max, got {list(t)}")
        if not lin and (self.plant.k_at or self.plant.mt_payload_kg):
            raise ValueError("a rotary axis takes no plant.k_at or plant.mt_payload_kg")
        if self.plant.k_at:
            if not self.travel_mm:
                raise ValueError("plant.k_at needs travel_mm (k is the stiffness at mid-travel)")
            mid = self.plant.k_at_m(0.5e-3 * (self.travel_mm[0] + self.travel_mm[1]))
            if abs(mid - self.plant.k) > 1e-3 * self.plant.k:
                raise ValueError(f"plant.k ({self.plant.k:.6g} N/m) must be k_at at mid-travel "
                                 f"({mid:.6g} N/m): k stays the mid-travel value")
        if self.schedule is not None:
            why = self.schedule.travel_reasons(self)
            if why:
                raise ValueError(why[0])
        return self

    def _derive_k_at(self) -> None:
        """plant.k_at (and k where omitted) from plant.screw at SUPPORT_POINTS across the travel."""
        p, sc = self.plant, self.plant.screw
        if self.kind != "linear":
            raise ValueError("a rotary axis takes no plant.screw")
        if not self.travel_mm:
            raise ValueError("plant.screw needs travel_mm (k_at is derived across the travel)")
        why = sc.travel_reason(self.travel_mm)
        if why:
            raise ValueError(why)
        pts = sc.support_points(self.travel_mm)
        mid = pts[len(pts) // 2][1]
        if p.k is not None and abs(p.k - mid) > 1e-3 * mid:
            raise ValueError(f"plant.k ({p.k:.6g} N/m) differs from plant.screw's K at mid-travel "
                             f"({mid:.6g} N/m): omit k (it is derived) or make them agree")
        # frozen model: the derived plant replaces the one given, once, while validating
        object.__setattr__(self, "plant", p.model_copy(update={"k_at": pts, "k": mid}))

    def at(self, position_m: float | None = None, payload_kg: float = 0.0) -> "Axis":
        """This axis with the table at ``position_m`` (k from k_at) carrying ``payload_kg`` (added
        to mt): the plant the model and the simulator use there. Rotary axes come back as they are."""
        if self.kind != "linear" or (position_m is None and not payload_kg):
            return self
        p = self.plant
        k = p.k if position_m is None else p.k_at_m(position_m)
        return self.model_copy(update={"plant": p.model_copy(update={"k": k, "mt": p.mt + payload_kg})})

    @property
    def mid_travel_si(self) -> float:
        """The middle of the travel, m or rad (0 where no travel is given)."""
        t = self.travel_si
        return 0.5 * (t[0] + t[1]) if t else 0.0

    @property
    def r_m_rad(self) -> float:
        """Lead conversion R = lead / 2π in m/rad (1 for rotary axes, position in rad)."""
        return self.lead_mm * 1e-3 / (2 * math.pi) if self.kind == "linear" else 1.0

    @property
    def travel_si(self) -> tuple[float, float] | None:
        """Travel limits in m (linear) or rad (rotary)."""
        if self.travel_mm:
            return (self.travel_mm[0] * 1e-3, self.travel_mm[1] * 1e-3)
        if self.travel_deg:
            return tuple(math.radians(v) for v in self.travel_deg)  # type: ignore[return-value]
        return None

    @property
    def max_following_error_si(self) -> float | None:
        """Following-error limit in m (linear) or rad (rotary)."""
        if self.max_following_error_mm:
            return self.max_following_error_mm * 1e-3
        if self.max_following_error_deg:
            return math.radians(self.max_following_error_deg)
        return None


class MachineInfo(Strict):
    """The [machine] table."""

    id: str = Field(pattern=r"^[a-z0-9_-]+$", max_length=64)
    name: str
    controller: str = "TNC640"
    sample_rate_hz: Annotated[float, Field(gt=0, le=100_000)]
    sync_groups: list[list[str]] = []


class Machine(Strict):
    """A whole machine file."""

    machine: MachineInfo
    axes: dict[str, Axis]
    tuning: Tuning = Tuning()

    @model_validator(mode="after")
    def _groups(self) -> "Machine":
        for name in self.axes:
            if name not in AXIS_NAMES:
                raise ValueError(f"axis name {name!r} is not one of {', '.join(AXIS_NAMES)}")
        seen: set[str] = set()
        for group in self.machine.sync_groups:
            for a in group:
                if a not in self.axes:
                    raise ValueError(f"sync_groups names axis {a!r}, which has no [axes.{a}] table")
                if a in seen:
                    raise ValueError(f"axis {a!r} is in more than one sync group")
                seen.add(a)
        return self

    @property
    def id(self) -> str:
        return self.machine.id

    def axis(self, name: str) -> Axis:
        """The named axis (case-insensitive), or a ConfigError listing the ones there are."""
        key = name.upper()
        if key not in self.axes:
            raise ConfigError(f"machine {self.id!r} has no axis {name!r}",
                              hint=f"use one of {', '.join(self.axes)}")
        return self.axes[key]

    def tuning_for(self, name: str) -> Tuning:
        """Axis-level tuning constraints, falling back to the machine's."""
        return self.axis(name).tuning or self.tuning

    def groups(self) -> list[list[str]]:
        """Sync groups, with every axis not in a group as a group of its own."""
        grouped = {a for g in self.machine.sync_groups for a in g}
        return [list(g) for g in self.machine.sync_groups] + [
            [a] for a in self.axes if a not in grouped]

    def with_gains(self, gains: dict[str, Gains]) -> "Machine":
        """A copy with some axes' gains replaced."""
        axes = {n: a.model_copy(update={"gains": gains[n]}) if n in gains else a
                for n, a in self.axes.items()}
        return self.model_copy(update={"axes": axes})


def parse(data: dict, source: str = "<machine>") -> Machine:
    """Validate a decoded machine table."""
    return validate(Machine, _filters_into_gains(data, source), source)


def _filters_into_gains(data: dict, source: str) -> dict:
    """``[[axes.<A>.filters]]`` are the axis's current-setpoint filters: they go into its gains
    (the one settings type, which is the only place they are kept)."""
    axes = data.get("axes") if isinstance(data, dict) else None
    if not isinstance(axes, dict) or not any(
            isinstance(a, dict) and "filters" in a for a in axes.values()):
        return data
    out = {}
    for name, a in axes.items():
        if isinstance(a, dict) and "filters" in a and isinstance(a.get("gains"), dict):
            a = dict(a)
            filters = a.pop("filters")
            if "filters" in a["gains"]:
                raise ConfigError(f"{source}: axes.{name}: filters given twice",
                                  hint="give them as [[axes.<A>.filters]] only")
            a["gains"] = {**a["gains"], "filters": filters}
        out[name] = a
    return {**data, "axes": out}


def load(spec: str | Path) -> Machine:
    """Load a machine by file path or built-in name (e.g. ``mcu5x``)."""
    text, source = _read(spec)
    return parse(loads(text, source), source)


def _read(spec: str | Path) -> tuple[str, str]:
    name = str(spec)
    if name in BUILTIN:
        return resources.files("machdr.shared.machines").joinpath(f"{name}.toml").read_text(), name
    path = Path(spec)
    if not path.is_file():
        raise ConfigError(f"machine file {name!r} not found",
                          hint=f"give a TOML file path or a built-in name ({', '.join(BUILTIN)})")
    return read_text(path, "machine file"), str(path)
