"""Tuning messages that cross a process boundary: recommendations, audit reports, monitoring.

Same conventions as ``messages.py`` (frozen, extra fields refused, versioned). A recommendation
carries the model it was computed from, so the agent can check it on its own before any write.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from .gains import Gains
from .messages import Ident, Message
from .model import Drive

Action = Literal["capture", "received", "pending", "applying", "applied", "refused", "rolled_back", "restored",
                 "aborted", "verified"]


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


class LoopPrediction(Message):
    """Predicted metrics of one loop (null margins are infinite)."""

    NAME: ClassVar[str] = "machdr.LoopPrediction"
    gm_db: float | None = None
    pm_deg: float | None = None
    peak_db: float | None = None
    bw_hz: float | None = None
    stable: bool = True


class AxisRecommendation(Message):
    """Recommended gains of one axis with the model and what the tuner predicts of them."""

    NAME: ClassVar[str] = "machdr.AxisRecommendation"
    axis: str = Field(pattern=r"^[XYZUVWABC]$")
    before: Gains
    after: Gains
    model: AxisModel
    predicted: dict[Literal["velocity", "position"], LoopPrediction]
    binding: list[str] = []
    infeasible: list[str] = []


class GroupBandwidth(Message):
    NAME: ClassVar[str] = "machdr.GroupBandwidth"
    axes: list[str]
    bw_hz: float | None


class Recommendation(Message):
    """The cloud's recommendation for (a sync group of) one machine."""

    NAME: ClassVar[str] = "machdr.Recommendation"
    rec_id: Ident
    machine_id: Ident
    seq: int = Field(ge=0, description="increases per machine; replays are refused")
    created_utc: str
    reason: str = ""
    method: str = ""
    groups: list[GroupBandwidth] = []
    axes: list[AxisRecommendation] = Field(min_length=1)


class AuditReport(Message):
    """One agent audit entry as reported to the cloud."""

    NAME: ClassVar[str] = "machdr.AuditReport"
    change_id: Ident
    machine_id: Ident
    at: float = Field(allow_inf_nan=False, description="unix time, s")
    axis: str | None = None
    action: Action
    rec_id: str | None = None
    before: dict | None = None
    after: dict | None = None
    reason: str = ""


class MonitorBlock(Message):
    """Monitoring samples of one axis at ``rate_hz`` from unix time ``t0_s`` (SI signals).

    ``seq`` counts the axis's blocks (a jump is a block lost on the way; a pause at the source
    is a later ``t0_s``). ``state`` is "exciting" if the axis was excited during the block;
    ``activity`` says what the agent was doing with the axis ("capture", "apply", ...).
    """

    NAME: ClassVar[str] = "machdr.MonitorBlock"
    machine_id: Ident
    axis: str
    seq: int = Field(ge=0)
    t0_s: float = Field(allow_inf_nan=False)
    rate_hz: float = Field(gt=0)
    position: list[float] = Field(max_length=100_000)
    following_error: list[float] = Field(max_length=100_000)
    current_a: list[float] = Field(max_length=100_000)
    speed_rad_s: list[float] = Field(max_length=100_000)
    gains: Gains
    state: str
    activity: Literal["", "capture", "apply", "verify", "rollback", "recovery"] = ""


class AgentStatus(Message):
    """What a running agent says about itself (published on change and periodically)."""

    NAME: ClassVar[str] = "machdr.AgentStatus"
    machine_id: Ident
    machine_name: str = ""
    driver: str
    policy: Literal["manual", "auto"]
    at: float = Field(allow_inf_nan=False)
    gains: dict[str, Gains]
    pending: list[str] = []
    spooled: int = 0
    last_capture: str | None = None
    last_recommendation: str | None = None
    last_applied: str | None = None
