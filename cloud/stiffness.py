"""The screw's stiffness along the travel (issue 18), from captures of one axis at several
positions: each identified alone, its table mode giving K/Mt (and K where Mt is known), then a
straight line K(x) = K0 + K1·x fitted by weighted least squares with its standard errors, and
support points for the machine file's ``plant.k_at``. Pure numerics on identifications."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from machdr.shared.errors import ModelError


@dataclass(frozen=True)
class Point:
    """One capture's identified table at one position."""

    position_mm: float
    k_mt: float              # K/Mt, 1/s²
    k_mt_stderr: float
    k: float | None          # N/m where Mt was given or fitted
    capture_id: str = ""


@dataclass(frozen=True)
class Fit:
    """K/Mt (and K) along the travel: at x_mm, value0 + slope·x_mm, with 1-σ errors."""

    axis: str
    points: list[Point]
    k_mt_0: float            # at x = 0
    k_mt_slope: float        # per mm
    k_mt_0_stderr: float
    k_mt_slope_stderr: float
    mt: float | None         # the table mass used to turn K/Mt into K (None: unknown)

    def k_mt_at(self, x_mm: float) -> float:
        return self.k_mt_0 + self.k_mt_slope * x_mm

    def variation(self, lo_mm: float, hi_mm: float) -> float:
        """Relative change of K over [lo, hi] about its middle: (K(hi) − K(lo)) / K(mid)."""
        mid = self.k_mt_at(0.5 * (lo_mm + hi_mm))
        return (self.k_mt_at(hi_mm) - self.k_mt_at(lo_mm)) / mid

    def k_at(self, xs_mm) -> list[list[float]] | None:
        """Support points [[x_mm, K N/m], ...] for the machine file (None without Mt)."""
        if self.mt is None:
            return None
        return [[float(x), float(self.mt * self.k_mt_at(x))] for x in xs_mm]

    def as_dict(self) -> dict:
        return {"axis": self.axis, "k_mt_0": self.k_mt_0, "k_mt_slope_per_mm": self.k_mt_slope,
                "k_mt_0_stderr": self.k_mt_0_stderr, "k_mt_slope_stderr": self.k_mt_slope_stderr,
                "mt": self.mt,
                "points": [{"position_mm": p.position_mm, "k_mt": p.k_mt, "k_mt_stderr": p.k_mt_stderr,
                            "k": p.k, "capture_id": p.capture_id} for p in self.points]}


def point(ident, position_m: float, capture_id: str = "", payload_kg: float = 0.0,
          mt: float | None = None) -> Point:
    """The table of one identification (of a linear axis with its table mode resolved), taken
    to the empty table: a capture carrying ``payload_kg`` measured K/(Mt + m), so its K/Mt is
    K/(Mt + m)·(Mt + m)/Mt with the empty table's ``mt`` (K does not change with the payload)."""
    g = ident.groups or {}
    if "k_mt" not in g:
        raise ModelError(f"axis {ident.axis}: no table mode identified at {1e3 * position_m:g} mm",
                         hint="capture both loops of a linear axis")
    scale = 1.0
    if payload_kg:
        if not mt:
            raise ModelError(f"axis {ident.axis}: the capture at {1e3 * position_m:g} mm carried "
                             f"{payload_kg:g} kg, and without the table's mass K/Mt cannot be taken "
                             "to the empty table", hint="give the axis's plant.mt, or captures "
                             "without a payload")
        scale = (mt + payload_kg) / mt
    return Point(position_mm=1e3 * position_m, k_mt=float(g["k_mt"]) * scale,
                 k_mt_stderr=float(g.get("k_mt_stderr") or 0.0) * scale,
                 k=ident.params.get("k"), capture_id=capture_id)


def fit(axis: str, points: list[Point], mt: float | None = None) -> Fit:
    """Weighted least squares of K/Mt against position (weights 1/σ², a floor of 0.1 % of the
    value so a point with a vanishing error cannot take the whole fit); at least two positions."""
    xs = sorted({round(p.position_mm, 6) for p in points})
    if len(xs) < 2:
        raise ModelError(f"axis {axis}: captures at {len(xs)} position(s); K along the travel "
                         "needs at least two", hint="capture at other positions: --position-mm")
    x = np.array([p.position_mm for p in points])
    y = np.array([p.k_mt for p in points])
    s = np.maximum([p.k_mt_stderr for p in points], 1e-3 * np.abs(y))
    a = np.column_stack([np.ones_like(x), x]) / s[:, None]
    coef, *_ = np.linalg.lstsq(a, y / s, rcond=None)
    cov = np.linalg.inv(a.T @ a)
    dof = len(points) - 2
    if dof > 0:   # scale by the scatter the line leaves, where there is some to see
        r = (y - (coef[0] + coef[1] * x)) / s
        cov = cov * max(float(r @ r) / dof, 1.0)
    return Fit(axis=axis, points=list(points), k_mt_0=float(coef[0]), k_mt_slope=float(coef[1]),
               k_mt_0_stderr=math.sqrt(cov[0, 0]), k_mt_slope_stderr=math.sqrt(cov[1, 1]), mt=mt)


def along_travel(axis_name: str, axis, idents) -> dict:
    """K along the travel from identifications at several positions (each carrying its
    ``position`` and ``payload_kg``; those without a table mode left out), for a design's
    ``stiffness``: the fit, its variation over the travel with its 1-σ error, the machine
    file's (from ``k_at``; 0 without), suggested ``k_at`` support points, and a warning where
    the two differ by more than 3σ and 5 % of K. {} with fewer than two positions."""
    pts = [point(i, i.position, payload_kg=i.payload_kg or 0.0, mt=axis.plant.mt)
           for i in idents if i.position is not None and "k_mt" in (i.groups or {})]
    if len({round(p.position_mm, 3) for p in pts}) < 2 or not axis.travel_mm:
        return {}
    f = fit(axis_name, pts, axis.plant.mt)
    lo, hi = axis.travel_mm
    mid = f.k_mt_at(0.5 * (lo + hi))
    var = f.variation(lo, hi)
    var_err = (hi - lo) * f.k_mt_slope_stderr / abs(mid)
    p = axis.plant
    file_var = (p.k_at_m(hi * 1e-3) - p.k_at_m(lo * 1e-3)) / p.k if p.k_at else 0.0
    out = {"positions_mm": sorted(x.position_mm for x in pts), "variation_over_travel": var,
           "variation_stderr": var_err, "machine_file_variation": file_var,
           "k_at": f.k_at([lo, 0.5 * (lo + hi), hi]), "fit": f.as_dict(), "warnings": []}
    if abs(var - file_var) > max(3 * var_err, 0.05):
        have = f"the machine file's k_at says {100 * file_var:+.0f} %" if p.k_at else \
            "the machine file has no k_at"
        out["warnings"].append(
            f"axis {axis_name}: K measured along the travel changes {100 * var:+.0f} % "
            f"(± {100 * var_err:.1f} %) and {have}: between and beyond the measured positions the "
            "robust cases follow the file; put the measured k_at in it (machdr-cloud stiffness)")
    return out
