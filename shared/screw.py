"""A ball screw's axial stiffness from its geometry (docs/model.md, "Stiffness from the screw").

The machine file's ``[axes.X.plant.screw]``: the shaft between the fixed bearing(s) and the nut is
a bar of stiffness E·A/a, in series with its bearing; with both ends fixed the two sides act in
parallel; the nut is in series with the lot. The loader turns it into ``plant.k_at`` support points
(:func:`Screw.support_points`), the one definition of K(x) the simulator and the tuner use.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from .tomlconfig import Strict

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]

# across the travel, uniform: the simulator's own grid (simulator/engine.py SCHEDULE_POINTS). Linear
# interpolation between them is within 1e-4 of K(x) for the docs/machine.md example; it is worst
# where the nut reaches a stiff bearing (1e10 N/m bearing and nut, nut at the bearing: 1.2 %)
SUPPORT_POINTS = 65


class Screw(Strict):
    """Ball-screw geometry and stiffnesses (mm in the file, SI in the methods)."""

    diameter_mm: Pos = Field(description="root (minor) diameter of the shaft, mm: A = π d²/4")
    fixed: Literal["one", "both"] = Field(
        description='"one": fixed bearing at fixed_at_mm, other end free or axially floating; '
        '"both": fixed bearings at fixed_at_mm and fixed_at_mm + length_mm')
    fixed_at_mm: float = Field(description="table position (axis coordinates, mm) at which the "
                               "nut would sit at the fixed bearing")
    length_mm: Pos | None = Field(None, description='"both" only: distance between the two fixed '
                                  "bearings, mm (the second at fixed_at_mm + length_mm)")
    bearing_n_per_m: Pos = Field(description="axial stiffness of each fixed bearing, N/m")
    nut_n_per_m: Pos = Field(description="axial stiffness of the nut, N/m")
    youngs_pa: Pos = Field(2.1e11, description="Young's modulus of the shaft, Pa (steel)")

    @model_validator(mode="after")
    def _length(self) -> "Screw":
        if self.fixed == "both" and self.length_mm is None:
            raise ValueError('fixed = "both" needs length_mm, the distance between the two fixed bearings')
        if self.fixed == "one" and self.length_mm is not None:
            raise ValueError('length_mm is for fixed = "both" only (one end fixed: the nut\'s '
                             "distance from fixed_at_mm is the shaft's length)")
        return self

    @property
    def ea_n(self) -> float:
        """E·A, N: the shaft's axial rigidity, A = π d²/4 on the root diameter."""
        return self.youngs_pa * math.pi * (self.diameter_mm * 1e-3) ** 2 / 4

    def _segments_m(self, position_m: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        a = position_m - self.fixed_at_mm * 1e-3
        if self.fixed == "one":
            return np.abs(a), None
        return a, self.length_mm * 1e-3 - a

    def shaft_n_per_m(self, position_m: float | np.ndarray) -> float | np.ndarray:
        """The shaft alone with the nut at ``position_m``: E·A/a (one end fixed), E·A·L/(a·(L−a))
        (both ends fixed: the two segments in parallel); inf with the nut at a bearing."""
        a, b = self._segments_m(np.asarray(position_m, float))
        with np.errstate(divide="ignore"):
            k = self.ea_n / a if b is None else self.ea_n / a + self.ea_n / b
        return k if np.ndim(k) else float(k)

    def axial_n_per_m(self, position_m: float | np.ndarray) -> float | np.ndarray:
        """K with the nut at ``position_m``: each side's shaft segment in series with its bearing,
        the sides in parallel (both ends fixed), then in series with the nut."""
        a, b = self._segments_m(np.asarray(position_m, float))
        side = 1 / (a / self.ea_n + 1 / self.bearing_n_per_m)
        if b is not None:
            side = side + 1 / (b / self.ea_n + 1 / self.bearing_n_per_m)
        k = 1 / (1 / side + 1 / self.nut_n_per_m)
        return k if np.ndim(k) else float(k)

    def travel_reason(self, travel_mm: tuple[float, float]) -> str | None:
        """Why the nut cannot cover this travel on this screw (None: it can)."""
        lo, hi = travel_mm
        x0 = self.fixed_at_mm
        if self.fixed == "one" and lo < x0 < hi:
            return (f"plant.screw.fixed_at_mm ({x0:g}) lies inside travel_mm {list(travel_mm)}: the "
                    "fixed bearing is at one end of the screw, beyond the travel")
        if self.fixed == "both" and not (x0 <= lo and hi <= x0 + self.length_mm):
            return (f"travel_mm {list(travel_mm)} is not between the fixed bearings at {x0:g} and "
                    f"{x0 + self.length_mm:g} mm (plant.screw fixed_at_mm, fixed_at_mm + length_mm)")
        return None

    def support_points(self, travel_mm: tuple[float, float],
                       n: int = SUPPORT_POINTS) -> list[tuple[float, float]]:
        """``k_at`` for this screw: K at ``n`` (odd: mid-travel is one) positions across the travel."""
        x_mm = np.linspace(travel_mm[0], travel_mm[1], n)
        return [(float(x), float(k)) for x, k in zip(x_mm, self.axial_n_per_m(x_mm * 1e-3))]
