"""The tuning result: one typed design per axis, per sync group and per machine.

``engine.tune_machine`` returns a :class:`MachineDesign`; ``machdr-cloud tune --json`` prints it,
the history stores it beside the recommendation, the report and the dashboard read it, and
:func:`recommendation` turns it into the signed wire message. Nothing here computes: the numbers
come from :mod:`.tune` and :mod:`machdr.shared.margins`.
"""

from __future__ import annotations

import datetime as dt
import uuid

from pydantic import BaseModel, ConfigDict, model_serializer

from machdr.shared.axismodel import AxisModel
from machdr.shared.gains import Gains
from machdr.shared.schedule import GainSchedule
from machdr.shared.recommendation import (AxisRecommendation, GroupBandwidth, Infeasible, Predicted,
                                          Recommendation, Spread)


class _Result(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, ser_json_inf_nan="strings")


class MethodSummary(_Result):
    """What one search method found for the axis alone (before synchronisation)."""

    after: Gains | None
    bw_hz: float | None
    feasible: bool
    infeasible: list[Infeasible] = []
    velocity_bw_hz: float | None = None


class AxisDesign(_Result):
    """The settings recommended for one axis, the model they were designed on, their predicted
    loop metrics (before and after), and the constraints that bind or could not be met."""

    axis: str
    method: str
    before: Gains
    after: Gains
    model: AxisModel
    identified: dict | None = None       # params and groups of the identification used
    predicted: Predicted          # velocity and position loops, and tracking
    predicted_before: Predicted
    binding: list[str] = []
    infeasible: list[Infeasible] = []
    limits: dict[str, float] = {}        # what the design holds on every case (the machine file's, or relaxed)
    tightened_limits: dict[str, float] = {}   # robust: what the nominal plant was designed to
    robustness: dict = {}                 # robust: nominal_bw_hz, robust_bw_hz, group_bw_hz, price_pct
    methods: dict[str, MethodSummary] = {}
    verified: dict | None = None          # python-control's cross-check of the design
    cases: list[dict] = []                # the plants the design holds on besides the nominal
    spread: Spread | None = None          # run-to-run spread over repeated capture sets
    schedule: GainSchedule | None = None  # settings along the travel ([tuning] schedule)
    schedule_points: list[dict] = []      # per point: best_bw_hz, bw_hz, worst, missed, cases
    stiffness: dict = {}                  # K along the travel measured at several positions

    @model_serializer(mode="wrap")
    def _without_empty(self, handler):
        """Without spread or schedule where there is none: a design from one capture set, not
        scheduled, keeps exactly its old shape (``tune --json``, the history)."""
        out = handler(self)
        if isinstance(out, dict):
            for k in ("spread", "schedule", "schedule_points", "tightened_limits", "robustness",
                      "stiffness"):
                if not getattr(self, k):
                    out.pop(k, None)
        return out


class GroupDesign(_Result):
    """A sync group and the common position bandwidth its axes were brought to."""

    axes: list[str]
    bw_hz: float | None
    limited_by: str | None = None


class MachineDesign(_Result):
    """The whole machine's design (``machdr-cloud tune --json``)."""

    machine: str
    method: str
    groups: list[GroupDesign] = []
    axes: list[AxisDesign] = []
    circle: list[dict] = []

    def bw_hz(self) -> float | None:
        """The first group's common bandwidth (one group per recommendation in the service)."""
        return self.groups[0].bw_hz if self.groups else None


def recommendation(design: MachineDesign, *, seq: int, reason: str) -> Recommendation:
    """The wire message for ``design`` (every axis it designed, with the model it used)."""
    axes = [AxisRecommendation(axis=a.axis, before=a.before, after=a.after, model=a.model,
                               predicted=a.predicted, binding=a.binding, infeasible=a.infeasible,
                               spread=a.spread, schedule=a.schedule)
            for a in design.axes]
    return Recommendation(rec_id=uuid.uuid4().hex, machine_id=design.machine, seq=seq,
                          created_utc=dt.datetime.now(dt.timezone.utc).isoformat(),
                          reason=reason, method=design.method,
                          groups=[GroupBandwidth(axes=g.axes, bw_hz=g.bw_hz) for g in design.groups],
                          axes=axes)
