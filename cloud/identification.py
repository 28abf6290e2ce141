"""The identification result of one axis and what it stands for: its type (what `identify
--json` prints and the history stores), its parsing from outside with one-line errors, the drive
constants identification takes as known, and the plant model an identification gives."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from machdr.shared.axismodel import AxisModel
from machdr.shared.errors import ModelError
from machdr.shared.gains import Gains
from machdr.shared.model import Drive

MU0 = 1e-6            # Mt·R²/Je of the rigid-motor limit (a model without mt, e.g. no table fit)


@dataclass(frozen=True)
class Known:
    """What identification takes as known for one axis: drive constants and, maybe, Mt."""

    kind: str
    kt: float
    r: float = 1.0
    current_loop_hz: float = 2000.0
    delay_s: float = 0.0
    mt: float | None = None

    @property
    def linear(self) -> bool:
        return self.kind == "linear"

    @classmethod
    def from_axis(cls, axis, mt: float | None = None) -> "Known":
        """From a machine-file axis; its plant (the simulator's truth) is *not* read."""
        return cls(kind=axis.kind, kt=axis.kt, r=axis.r_m_rad, current_loop_hz=axis.current_loop_hz,
                   delay_s=axis.delay_s, mt=mt if axis.kind == "linear" else None)


class Identification(BaseModel):
    """The identification of one axis (SI), as ``machdr-cloud identify --json`` prints it and the
    history stores it; :meth:`axis_model` gives the plant model the tuner designs on."""

    model_config = ConfigDict(extra="forbid", frozen=True, ser_json_inf_nan="strings")
    axis: str
    kind: Literal["linear", "rotary"]
    params: dict[str, float | None]
    stderr: dict[str, float | None]
    fit_error: float
    coherence_mean: float
    coherence_min: float | None = None          # the lowest γ² over the fitted band
    resonance_hz: float | None = None           # the locked-rotor table mode √(K/Mt)/2π
    damping_ratio: float | None = None
    resonance_hz_stderr: float | None = None    # their 1-σ errors (what a notch is made robust to)
    damping_ratio_stderr: float | None = None
    bw_hz: float | None = None
    warnings: list[str] = []
    effective: dict[str, float] = {}
    groups: dict[str, float] = {}
    mt_source: Literal["given", "fitted", "unknown"] | None = None
    margins: dict[str, dict] = {}
    gains: Gains
    loops: list[str] = []
    solver: str = "lsq"
    friction: dict | None = None
    position: float | None = Field(None, allow_inf_nan=False)   # where the axis stood when captured, m or rad
    payload_kg: float | None = Field(None, ge=0, allow_inf_nan=False)   # the payload it stated (--payload-kg)

    def as_dict(self) -> dict:
        return self.model_dump(mode="json")

    @classmethod
    def parse(cls, doc, where: str = "models file") -> "Identification":
        """A document read from outside (a models file, the history) as an Identification, or a
        one-line ModelError naming the field."""
        if not isinstance(doc, dict):
            raise ModelError(f"{where}: a model must be a JSON object, got {type(doc).__name__}",
                             hint="pass the JSON that `machdr-cloud identify --json` prints")
        axis = doc.get("axis")
        if not isinstance(doc.get("params"), dict):
            raise ModelError(f"model of axis {axis!r} has no params table",
                             hint="pass the JSON that `machdr-cloud identify --json` prints")
        for key in ("jm", "bm"):
            _number(doc, "params", key, axis, key == "jm")
        for table in ("params", "groups"):
            for key, v in (doc.get(table) or {}).items():
                if v is not None and not key.endswith("_stderr"):
                    _number(doc, table, key, axis, key not in ("bm", "ct", "ct_mt"))
        _check_errors(doc, axis)
        try:
            return cls.model_validate(doc)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            raise ModelError(f"model of axis {axis!r}: {loc} = {err.get('input')!r}: {err['msg']}",
                             hint="pass the JSON that `machdr-cloud identify --json` prints") from None

    def axis_model(self, known: "Known") -> AxisModel:
        """The plant model this identification stands for (see :func:`drive_of`)."""
        doc = {"axis": self.axis, "params": self.params, "groups": self.groups}
        return AxisModel.from_drive(self.axis.upper(), drive_of(doc, known),
                                    source="identified", stderr=self.stderr,
                                    position=self.position, payload_kg=self.payload_kg or 0.0)


ERROR_SPAN = 1e3     # a standard error above this many times its value bounds nothing


def _check_errors(doc: dict, axis) -> None:
    """Each standard error finite, >= 0 and at most ERROR_SPAN times its parameter (a damping's,
    which may be ~0: times the inertia or mass it goes with, per second); a payload below the
    identified table mass, which includes it. A one-line ModelError otherwise: the robust
    design perturbs the model by these, so a NaN would silently drop a case and 1e300 break it."""
    hint = "pass the JSON that `machdr-cloud identify --json` prints"
    p, err = doc["params"], doc.get("stderr") or {}
    if not isinstance(err, dict):
        raise ModelError(f"model of axis {axis!r}: stderr must be a table", hint=hint)
    scale = {"bm": p.get("jm"), "ct": p.get("mt")}
    for key, s in err.items():
        if s is None:
            continue
        ok = isinstance(s, (int, float)) and not isinstance(s, bool) and math.isfinite(s) and s >= 0
        v = p.get(key)
        ref = scale[key] if key in scale else v    # a damping may be ~0: its inertia sets the scale
        if not ok or (isinstance(ref, (int, float)) and ref > 0 and s > ERROR_SPAN * ref):
            raise ModelError(f"model of axis {axis!r}: stderr.{key} = {s!r} is not a standard error "
                             f"of {key} = {v!r} (finite, >= 0, at most {ERROR_SPAN:g} times "
                             f"{'the value' if key not in scale else 'jm' if key == 'bm' else 'mt'})",
                             hint=hint)
    pay, mt = doc.get("payload_kg"), p.get("mt")
    if isinstance(pay, (int, float)) and isinstance(mt, (int, float)) and pay >= mt:
        raise ModelError(f"model of axis {axis!r}: payload_kg = {pay!r} is not below the identified "
                         f"table mass mt = {mt!r}, which includes it", hint=hint)


def _number(doc: dict, table: str, key: str, axis, positive: bool) -> float:
    """doc[table][key] as a finite number (> 0, or >= 0), else a ModelError naming it."""
    v = (doc.get(table) or {}).get(key)
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if not ok or (v <= 0 if positive else v < 0):
        want = "a finite number > 0" if positive else "a finite number >= 0"
        raise ModelError(f"model of axis {axis!r}: {table}.{key} = {v!r} is not {want}",
                         hint="pass the JSON that `machdr-cloud identify --json` prints")
    return float(v)


def drive_of(model_doc: dict, known: Known) -> Drive:
    """The Drive an identified model (the dict :meth:`Identification.as_dict` gives) stands for.

    With mt given the coupled model is rebuilt; with mt null the rigid-motor limit is used
    (Mt·R² = MU0·Je, table from the groups K/Mt and Ct/Mt), as in the fit. Every number is
    checked (finite, positive; damping non-negative): a model file is outside input.
    """
    axis = model_doc.get("axis")
    if not isinstance(model_doc.get("params"), dict):
        raise ModelError(f"model of axis {axis!r} has no params table",
                         hint="pass the JSON that `machdr-cloud identify --json` prints")
    p = model_doc["params"]
    base = dict(kt=known.kt, r=known.r, current_loop_hz=known.current_loop_hz,
                delay_s=known.delay_s)
    jm, bm = (_number(model_doc, "params", "jm", axis, True),
              _number(model_doc, "params", "bm", axis, False))
    if known.kind != "linear":
        return Drive(kind="rotary", jm=jm, bm=bm, **base)
    if all(p.get(k) is not None for k in ("mt", "ct", "k")):
        mt, ct, k = (_number(model_doc, "params", n, axis, n != "ct") for n in ("mt", "ct", "k"))
        return Drive(kind="linear", jm=jm, bm=bm, mt=mt, ct=ct, k=k, **base)
    g = model_doc.get("groups") or {}
    if g.get("k_mt") is None or g.get("ct_mt") is None:
        raise ModelError(f"model of linear axis {axis!r} has neither mt/ct/k "
                         "nor groups.k_mt/ct_mt", hint="identify it with a position-loop capture")
    r2 = known.r ** 2
    mt = MU0 * jm / r2
    ct = _number(model_doc, "groups", "ct_mt", axis, False) * mt
    return Drive(kind="linear", jm=jm - mt * r2, bm=bm - ct * r2, mt=mt, ct=ct,
                 k=_number(model_doc, "groups", "k_mt", axis, True) * mt, **base)
