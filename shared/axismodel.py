"""The model of one axis's plant: identified (with its uncertainty) or from the machine file.

One definition used end to end: identification produces it, the history stores it, the tuner
designs on it, the recommendation carries it and the agent checks the recommendation on it.
:meth:`AxisModel.drive` gives the numeric form (:class:`machdr.shared.model.Drive`).
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_serializer

from .messages import Message
from .model import Drive
from .schedule import drive_at as schedule_drive_at, drive_from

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
    position: float | None = Field(None, allow_inf_nan=False, description="where the axis stood "
                                   "when identified, m or rad (None: mid-travel, as a machine file's plant)")
    payload_kg: float = Field(0.0, ge=0, allow_inf_nan=False, description="the payload it carried then")

    @model_serializer(mode="wrap")
    def _without_place(self, handler):
        """Serialised without ``position``/``payload_kg`` when unset: a model of today keeps its
        shape and bytes (and a recommendation's signature)."""
        out = handler(self)
        if isinstance(out, dict):
            if self.position is None:
                out.pop("position", None)
            if not self.payload_kg:
                out.pop("payload_kg", None)
        return out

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
                   stderr: dict | None = None, position: float | None = None,
                   payload_kg: float = 0.0) -> "AxisModel":
        """From a scalar :class:`Drive` (table fields dropped on rotary axes)."""
        table = dict(mt=float(d.mt), ct=float(d.ct), k=float(d.k)) if d.linear else {}
        return cls(axis=name, kind=d.kind, jm=float(d.jm), bm=float(d.bm), kt=float(d.kt),
                   r_m_rad=float(d.r), current_loop_hz=float(d.current_loop_hz),
                   delay_s=float(d.delay_s), source=source, stderr=dict(stderr or {}),
                   position=position, payload_kg=payload_kg, **table)

    def drive_at(self, axis, position_m: float | None, payload_kg: float = 0.0) -> Drive:
        """The plant with the table at ``position_m`` carrying ``payload_kg``: carried from where
        this model was identified (:func:`machdr.shared.schedule.drive_from`, then ``drive_at``;
        ``axis`` the machine file's, for its k_at)."""
        ref = drive_from(self.drive(), axis, self.position, self.payload_kg)
        return schedule_drive_at(ref, axis, position_m, payload_kg)
