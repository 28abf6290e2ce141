"""The model of one axis's plant: identified (with its uncertainty) or from the machine file.

One definition used end to end: identification produces it, the history stores it, the tuner
designs on it, the recommendation carries it and the agent checks the recommendation on it.
:meth:`AxisModel.drive` gives the numeric form (:class:`machdr.shared.model.Drive`).
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from .messages import Message
from .model import Drive

PARAMS = ("jm", "bm", "mt", "ct", "k")


class AxisModel(Message):
    """Identified (or file) parameters of one axis, SI; table fields None on rotary axes."""

    NAME: ClassVar[str] = "machdr.AxisModel"
    axis: str = Field(pattern=r"^[XYZUVWABC]$")
    kind: Literal["linear", "rotary"]
    jm: float = Field(gt=0, allow_inf_nan=False)
    bm: float = Field(ge=0, allow_inf_nan=False)
    mt: float | None = Field(None, gt=0, allow_inf_nan=False)
    ct: float | None = Field(None, ge=0, allow_inf_nan=False)
    k: float | None = Field(None, gt=0, allow_inf_nan=False)
    kt: float = Field(gt=0, allow_inf_nan=False)
    r_m_rad: float = Field(gt=0, allow_inf_nan=False)
    current_loop_hz: float = Field(gt=0, allow_inf_nan=False)
    delay_s: float = Field(ge=0, allow_inf_nan=False)
    source: Literal["identified", "machine-file"] = "identified"
    stderr: dict[str, float | None] = Field(
        default_factory=dict, description="1-σ standard errors of the identified parameters")

    def drive(self) -> Drive:
        table = dict(mt=self.mt, ct=self.ct, k=self.k) if self.kind == "linear" else {}
        return Drive(kind=self.kind, jm=self.jm, bm=self.bm, kt=self.kt, r=self.r_m_rad,
                     current_loop_hz=self.current_loop_hz, delay_s=self.delay_s, **table)

    @classmethod
    def from_axis(cls, name: str, axis, source: str = "machine-file") -> "AxisModel":
        """From a machine file's axis (its ``plant`` table)."""
        p = axis.plant
        return cls(axis=name, kind=axis.kind, jm=p.jm, bm=p.bm, mt=p.mt, ct=p.ct, k=p.k,
                   kt=axis.kt, r_m_rad=axis.r_m_rad, current_loop_hz=axis.current_loop_hz,
                   delay_s=axis.delay_s, source=source)

    @classmethod
    def from_drive(cls, name: str, d: Drive, source: str = "identified",
                   stderr: dict | None = None) -> "AxisModel":
        """From a scalar :class:`Drive` (table fields dropped on rotary axes)."""
        table = dict(mt=float(d.mt), ct=float(d.ct), k=float(d.k)) if d.linear else {}
        return cls(axis=name, kind=d.kind, jm=float(d.jm), bm=float(d.bm), kt=float(d.kt),
                   r_m_rad=float(d.r), current_loop_hz=float(d.current_loop_hz),
                   delay_s=float(d.delay_s), source=source, stderr=dict(stderr or {}), **table)
