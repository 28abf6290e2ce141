"""Every model that crosses a process boundary survives its own wire format: any valid instance,
dumped to JSON bytes and parsed back, is the same instance (and dumps to the same bytes).

The instances are generated from the models' own field types and constraints (``gt``, ``pattern``,
``max_length``, literals, nested models, non-finite floats where a field allows them), so a new
field is covered as soon as it exists. The :class:`~machdr.shared.messages.Message` subclasses are
found by importing every ``machdr`` module: a new message model is covered without editing this
file; :func:`test_discovery_finds_the_known_models` keeps the discovery honest.
"""

from __future__ import annotations

import importlib
import math
import pkgutil
import types
import typing
from functools import cache
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ConfigDict

from machdr.shared.messages import Message, MessageError

PACKAGES = ("machdr.shared", "machdr.agent", "machdr.cloud", "machdr.simulator")


def _import_all() -> None:
    """Import every module of the four packages, so every Message subclass is defined."""
    for name in PACKAGES:
        pkg = importlib.import_module(name)
        for info in pkgutil.walk_packages(pkg.__path__, f"{name}."):
            importlib.import_module(info.name)


def _subclasses(cls: type) -> set[type]:
    out = set()
    for sub in cls.__subclasses__():
        out |= {sub} | _subclasses(sub)
    return out


def _nested(model: type[BaseModel]) -> set[type[BaseModel]]:
    """The models a model's fields contain (at any depth, through lists, dicts and unions)."""
    out: set[type[BaseModel]] = set()

    def walk(tp: Any) -> None:
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            if tp not in out:
                out.add(tp)
                for f in tp.model_fields.values():
                    walk(f.annotation)
        for arg in get_args(tp):
            walk(arg)

    walk(model)
    return out


def boundary_models() -> list[type[BaseModel]]:
    """Message subclasses defined in machdr, the other wire/history models, and their parts."""
    from machdr.cloud.design import MachineDesign
    from machdr.cloud.identification import Identification
    from machdr.shared.gains import Gains
    from machdr.shared.signing import SignedEnvelope
    _import_all()
    roots = {m for m in _subclasses(Message) if m.__module__.startswith("machdr.")}
    roots |= {SignedEnvelope, Gains, Identification, MachineDesign}
    models = set().union(*(_nested(m) for m in roots))
    return sorted(models, key=lambda m: f"{m.__module__}.{m.__qualname__}")


MODELS = boundary_models()


# --- instances from field types and constraints ---------------------------------------------------

def _constraints(metadata) -> dict[str, Any]:
    """gt/ge/lt/le/min_length/max_length/pattern/allow_inf_nan from pydantic's field metadata."""
    out: dict[str, Any] = {}
    for m in metadata:
        for key in ("gt", "ge", "lt", "le", "min_length", "max_length", "pattern", "allow_inf_nan"):
            v = getattr(m, key, None)
            if v is not None:
                out[key] = v
    return out


# Values of an untyped ``dict`` field: any JSON document. Finite floats only: an untyped field
# has no float type to turn the strings "NaN"/"Infinity" back into (typed fields do, below).
JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**53), 2**53) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=8)


def _float(c: dict, finite_only: bool) -> st.SearchStrategy[float]:
    allow = c.get("allow_inf_nan", not finite_only)
    lo = c.get("gt", c.get("ge"))
    hi = c.get("lt", c.get("le"))
    return st.floats(min_value=lo, max_value=hi, exclude_min="gt" in c, exclude_max="lt" in c,
                     allow_nan=allow and lo is None and hi is None, allow_infinity=allow)


def _int(c: dict) -> st.SearchStrategy[int]:
    lo = c["gt"] + 1 if "gt" in c else c.get("ge")
    hi = c["lt"] - 1 if "lt" in c else c.get("le")
    return st.integers(min_value=lo, max_value=hi)


def _str(c: dict) -> st.SearchStrategy[str]:
    lo, hi = c.get("min_length", 0), c.get("max_length")
    if "pattern" in c:
        s = st.from_regex(c["pattern"], fullmatch=True)
        return s.filter(lambda v: lo <= len(v) and (hi is None or len(v) <= hi))
    return st.text(min_size=lo, max_size=min(hi or 12, 12))


def strategy(tp: Any, metadata=(), finite_only: bool = False) -> st.SearchStrategy:
    """Valid values of annotation ``tp`` under pydantic field ``metadata``."""
    c = _constraints(metadata)
    origin, args = get_origin(tp), get_args(tp)
    if origin is Annotated:
        return strategy(args[0], [*metadata, *_field_metadata(args[1:])], finite_only)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return instances(tp)
    if origin is Literal:
        return st.sampled_from(args)
    if origin in (Union, types.UnionType):
        return st.one_of(*(strategy(a, metadata, finite_only) for a in args))
    if tp is type(None):
        return st.none()
    if tp is bool:
        return st.booleans()
    if tp is int:
        return _int(c)
    if tp is float:
        return _float(c, finite_only)
    if tp is str:
        return _str(c)
    if tp is typing.Any:
        return JSON
    if tp is dict:   # untyped: a JSON object
        return st.dictionaries(st.text(max_size=8), JSON, max_size=3)
    if origin is list:
        return st.lists(strategy(args[0], (), finite_only), min_size=c.get("min_length", 0),
                        max_size=min(c.get("max_length", 4), 4))
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:   # a variable-length tuple
        return st.lists(strategy(args[0], (), finite_only), min_size=c.get("min_length", 0),
                        max_size=min(c.get("max_length", 4), 4)).map(tuple)
    if origin is tuple:                                              # a fixed-length tuple
        return st.tuples(*(strategy(a, (), finite_only) for a in args))
    if origin is dict:
        return st.dictionaries(strategy(args[0]), strategy(args[1], (), finite_only),
                               min_size=c.get("min_length", 0), max_size=3)
    raise NotImplementedError(f"no strategy for {tp!r}: teach strategy() this type")


def _field_metadata(items) -> list:
    out = []
    for m in items:
        out.extend(getattr(m, "metadata", [m]))
    return out


@cache
def instances(model: type[BaseModel]) -> st.SearchStrategy[BaseModel]:
    """Valid instances of ``model``: required fields always, the others sometimes (default)."""
    if model.__name__ == "GainSchedule":   # cross-field rules: sorted points, one filter set
        return st.lists(instances(model.model_fields["points"].annotation.__args__[0]), min_size=2,
                        max_size=4).map(lambda pts: _schedule(model, pts))
    finite_only = model.model_config.get("allow_inf_nan") is False
    required, optional = {}, {}
    for name, f in model.model_fields.items():
        s = strategy(f.annotation, f.metadata, finite_only)
        (required if f.is_required() else optional)[name] = s
    return st.fixed_dictionaries(required, optional=optional).map(model.model_validate)


def _schedule(model, pts):
    """Points at increasing positions sharing the first point's filters and smoothing time."""
    g0 = pts[0].gains
    xs = sorted({p.position_mm for p in pts})
    if len(xs) < len(pts):
        xs = [float(i) for i in range(len(pts))]
    return model(points=[p.model_copy(update={"position_mm": x, "gains": p.gains.model_copy(
        update={"filters": g0.filters, "ff_time_s": g0.ff_time_s})}) for x, p in zip(xs, pts)])


# --- the tests ------------------------------------------------------------------------------------

def _same(a: Any, b: Any) -> bool:
    """Equal, NaN equal to NaN (a model's ``==`` says NaN != NaN)."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


def _parse(model: type[BaseModel], data: bytes) -> BaseModel:
    """What a receiver calls: ``from_bytes`` for messages, pydantic's JSON parser otherwise (as
    ``signing.Verifier`` parses a SignedEnvelope)."""
    if issubclass(model, Message):
        return model.from_bytes(data)
    return model.model_validate_json(data)


def _round_trip(model: type[BaseModel], m: BaseModel) -> None:
    data = m.to_bytes() if hasattr(m, "to_bytes") else m.model_dump_json().encode()   # as sent
    back = _parse(model, data)
    assert type(back) is model
    assert back.model_dump_json().encode() == data
    assert _same(back.model_dump(), m.model_dump())
    if '"NaN"' not in data.decode():
        assert back == m


SETTINGS = settings(max_examples=30, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.__qualname__)
def test_round_trip(model):
    SETTINGS(given(instances(model))(lambda m: _round_trip(model, m)))()


def test_the_property_catches_a_lossy_model():
    """A float field that allows NaN but sends it as null (pydantic's default) does not survive:
    the property finds it, so a passing round trip means something."""

    class Lossy(Message):
        model_config = ConfigDict(ser_json_inf_nan="null")
        x: float

    with pytest.raises((AssertionError, MessageError)):
        settings(SETTINGS, max_examples=200)(given(instances(Lossy))(lambda m: _round_trip(Lossy, m)))()


def test_discovery_finds_the_known_models():
    from machdr.cloud import design, identify
    from machdr.shared import axismodel, gains, messages, recommendation, signing
    known = {*messages.ALL, axismodel.AxisModel, gains.Gains, signing.SignedEnvelope,
             identify.Identification, design.MachineDesign, design.AxisDesign, design.GroupDesign,
             design.MethodSummary, recommendation.Recommendation, recommendation.AxisRecommendation,
             recommendation.LoopPrediction, recommendation.Infeasible, recommendation.GroupBandwidth,
             recommendation.AuditReport, recommendation.MonitorBlock, recommendation.AgentStatus}
    assert known <= set(MODELS), known - set(MODELS)
    # every message module's models are Message subclasses: one base, found without a list
    for mod in (messages, recommendation, axismodel):
        defined = {v for v in vars(mod).values()
                   if isinstance(v, type) and issubclass(v, BaseModel) and v.__module__ == mod.__name__}
        defined -= {Message}
        assert defined <= set(MODELS) and all(issubclass(v, Message) for v in defined), mod
