"""Tuning messages that cross a process boundary: recommendations, audit reports, monitoring.

Same conventions as ``messages.py`` (frozen, extra fields refused, versioned). A recommendation
carries the model it was computed from, so the agent can check it on its own before any write.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_serializer

from .gains import Gains
from .schedule import GainSchedule
from .messages import Ident, Message
from .axismodel import AxisModel

# What an audit entry records (agent/audit.py writes them, AuditReport carries them)
Action = Literal["capture", "received", "pending", "applying", "applied", "refused", "rolled_back",
                 "aborted", "verified"]


class LoopPrediction(Message):
    """Predicted metrics of one loop (null margins are infinite)."""

    NAME: ClassVar[str] = "machdr.LoopPrediction"
    gm_db: float | None = None
    pm_deg: float | None = None
    peak_db: float | None = None
    bw_hz: float | None = None
    stable: bool = True


class TrackingPrediction(Message):
    """Predicted tracking x/x_ref of one axis (feedforward included) and what it means for a
    circle of radius R at feed v, from the linear model at ω = v/R (docs/tuning.md)."""

    NAME: ClassVar[str] = "machdr.TrackingPrediction"
    peak_db: float | None = Field(None, description="max |T(jω)| over all ω, dB")
    bw_hz: float | None = Field(None, description="where |T| first falls below -3 dB")
    circle_radial_um: float | None = Field(None, description="R·| |T(jω)| − 1 |, µm")
    following_um: float | None = Field(None, description="R·|1 − T(jω)|, µm")
    radius_mm: float | None = Field(None, description="the circle test's radius R")
    feed_mm_min: float | None = Field(None, description="the circle test's feed v")


class WorstPrediction(Message):
    """Each loop's metrics at their worst over the cases a design was made to hold on (positions
    along the travel, payloads, the model's ±kσ: docs/tuning.md, "Robust design")."""

    NAME: ClassVar[str] = "machdr.WorstPrediction"
    velocity: LoopPrediction
    position: LoopPrediction
    cases: int = Field(ge=1, description="how many plants the worst is taken over")
    case: dict[str, str] = Field({}, description="which case gave each worst metric, e.g. "
                                 "{'position.gm_db': 'x -300 mm, payload 250 kg'}")


# What a design predicts of one axis: each loop's metrics, its tracking, and (where it was made to
# hold on several plants) each loop's worst case
Predicted = dict[Literal["velocity", "position", "tracking", "worst"],
                 LoopPrediction | TrackingPrediction | WorstPrediction]


# The repeatability targets (issue 18): five repeated capture sets give recommended gains
# within 1 % and a table mode within 0.5 % (relative spread, see Spread)
SPREAD_TARGETS = {"gains": 0.01, "mode_hz": 0.005}


class QuantitySpread(Message):
    """One quantity over ``n`` repeated capture sets: mean, sample std (ddof 1), std/|mean| and
    (max − min)/|mean| (what the issue's targets are stated in)."""

    NAME: ClassVar[str] = "machdr.QuantitySpread"
    n: int = Field(ge=2)
    mean: float
    std: float = Field(ge=0)
    rel_std: float | None = Field(None, description="std / |mean| (null where the mean is 0)")
    rel_range: float | None = Field(None, description="(max − min) / |mean|")
    target: float | None = Field(None, description="the largest rel_range the issue allows")
    exceeded: bool = False


class Spread(Message):
    """The run-to-run spread of one axis over repeated capture sets at one position: every
    identified parameter, the recommended settings, and the coherence of the sets' FRFs
    (docs/identification.md, "Run-to-run spread")."""

    NAME: ClassVar[str] = "machdr.Spread"
    sets: int = Field(ge=2, description="how many capture sets (each identified alone)")
    position: float | None = Field(None, description="where they were captured, m or rad")
    capture_ids: list[str] = []
    params: dict[str, QuantitySpread] = Field({}, description="je, be, mt, ct, k, mode_hz, damping")
    gains: dict[str, QuantitySpread] = Field({}, description="kpp, kvp, kvi (and feedforward), "
                                             "each set designed as the recommendation was")
    coherence_min: float | None = Field(None, description="lowest γ² over the fitted band of any set")
    coherence_mean: float | None = Field(None, description="mean over the sets of their band means")
    warnings: list[str] = []


class Infeasible(Message):
    """A constraint the design could not meet: its limit, what the design needs, and why."""

    NAME: ClassVar[str] = "machdr.Infeasible"
    constraint: str = Field(max_length=64)
    limit: float | None = None
    needed: float | None = None
    relaxed_by: float | None = None
    reason: str = ""

    def text(self) -> str:
        return f"{self.constraint}: {self.reason}".strip()


class AxisRecommendation(Message):
    """Recommended gains of one axis with the model and what the tuner predicts of them."""

    NAME: ClassVar[str] = "machdr.AxisRecommendation"
    axis: str = Field(pattern=r"^[XYZUVWABC]$")
    before: Gains
    after: Gains
    model: AxisModel
    predicted: Predicted
    binding: list[str] = []
    infeasible: list[Infeasible] = []
    spread: Spread | None = Field(None, description="run-to-run spread, where the axis was "
                                  "captured more than once at one position")
    schedule: GainSchedule | None = Field(
        None, description="settings at support points along the travel, run instead of after "
        "where the control supports it (docs/tuning.md, Scheduled settings); absent: after alone")

    @model_serializer(mode="wrap")
    def _without_empty(self, handler):
        """Serialised without ``spread`` or ``schedule`` when there is none: a recommendation
        from one capture set, not scheduled, keeps its shape and bytes (and its signature)."""
        out = handler(self)
        if isinstance(out, dict):
            for k in ("spread", "schedule"):
                if getattr(self, k) is None:
                    out.pop(k, None)
        return out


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
