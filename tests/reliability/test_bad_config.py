"""Machine and config files: every invalid value gets a one-line ConfigError naming its key.

Property tests over the schemas: every key of a valid machine file (the built-in mcu5x), of a
full agent.toml and of a full cloud.toml (every section written out, so every field is there) is
replaced in turn by values of the wrong type, and an unknown key is added at every table level;
each must give a ConfigError whose one line contains the dotted key path (``axes.X.plant.jm``).
Non-finite numbers (TOML has ``nan`` and ``inf``) are tested per float key on their own.
"""

from __future__ import annotations

import copy
import math
import tomllib
from importlib import resources

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from machdr.agent import config as agent_config
from machdr.cloud import config as cloud_config
from machdr.shared import machine
from machdr.shared.errors import ConfigError


def machine_doc() -> dict:
    """mcu5x.toml with every optional table written out (tuning, bounds, realism), so that every
    field of Machine is a key of the document."""
    d = tomllib.loads(resources.files("machdr.shared.machines").joinpath("mcu5x.toml").read_text())
    d["tuning"] = machine.Tuning().model_dump(mode="json")
    y = d["axes"]["Y"]
    y["tuning"] = machine.Tuning().model_dump(mode="json")
    y["bounds"] = {"kpp": [5.0, 150.0], "kvp": [2.0, 50.0], "kvi": [0.0, 5000.0]}
    y["realism"] = machine.Realism().model_dump(mode="json")
    return d


def agent_doc() -> dict:
    d = agent_config.AgentConfig().model_dump(mode="json")
    d["zenoh"]["connect"] = ["tcp/127.0.0.1:7447"]
    return d


def cloud_doc() -> dict:
    d = cloud_config.CloudConfig().model_dump(mode="json")
    d["machines"] = {"mcu5x": {"file": "mcu5x", "mass_kg": {"Y": 600.0}}}
    return d


def parse_machine(d):
    return machine.parse(d, "m.toml")


def parse_agent(d):
    return agent_config.parse(d, "agent.toml")


def parse_cloud(d):
    return cloud_config.parse(d, "cloud.toml")


SCHEMAS = {"machine": (machine_doc, parse_machine), "agent": (agent_doc, parse_agent),
           "cloud": (cloud_doc, parse_cloud)}
# Tables whose keys are data, not fields (an extra key there is a new entry, not a typo).
MAPS = {("machines", "mcu5x", "mass_kg")}


def leaves(doc, prefix=()):
    """(path, value) of every scalar or list value, lists walked into by index."""
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from leaves(v, prefix + (k,))
    elif isinstance(doc, list):
        yield prefix, doc
        for i, v in enumerate(doc):
            yield from leaves(v, prefix + (i,))
    else:
        yield prefix, doc


def tables(doc, prefix=()):
    if isinstance(doc, dict):
        yield prefix
        for k, v in doc.items():
            yield from tables(v, prefix + (k,))


def put(doc, path, value):
    d = copy.deepcopy(doc)
    x = d
    for p in path[:-1]:
        x = x[p]
    x[path[-1]] = value
    return d


def wrong_values(v) -> list:
    """Values of a type the key cannot have (pydantic lax mode included)."""
    if isinstance(v, bool):
        return ["maybe", 2, [True]]
    if isinstance(v, (int, float)):
        return ["fast", [1.0], {"a": 1}]
    if isinstance(v, str):
        return [5, ["x"], {"a": "b"}]
    if isinstance(v, list):
        return ["x", 5, {"a": 1}]
    if v is None:
        return [["x"], {"a": 1}]
    return [object()]


def dotted(path) -> str:
    return ".".join(str(p) for p in path)


def cases(schema: str):
    doc = SCHEMAS[schema][0]()
    out = []
    for path, v in leaves(doc):
        for w in wrong_values(v):
            out.append((path, w))
    return out


def assert_names(schema: str, doc: dict, key: str) -> str:
    parse = SCHEMAS[schema][1]
    with pytest.raises(ConfigError) as ei:
        parse(doc)
    line = ei.value.oneline()
    assert "\n" not in line, line
    assert key in line, f"{key!r} not in {line!r}"
    return line


@pytest.mark.parametrize("schema", sorted(SCHEMAS))
def test_the_base_documents_are_valid(schema):
    make, parse = SCHEMAS[schema]
    parse(make())


@pytest.mark.parametrize("schema", sorted(SCHEMAS))
def test_every_key_with_a_wrong_type_is_named(schema):
    """Exhaustive over the keys: each leaf (and each list element) × 3 wrong-typed values."""
    doc = SCHEMAS[schema][0]()
    n = 0
    for path, w in cases(schema):
        assert_names(schema, put(doc, path, w), dotted(path))
        n += 1
    print(f"{schema}: {n} invalid values, each named")
    assert n > 30


@pytest.mark.parametrize("schema", sorted(SCHEMAS))
def test_a_quoted_number_or_boolean_is_refused_and_named(schema):
    """``kt = "0.5"`` or ``verify = "true"`` is a mistake in TOML, not a number to coerce."""
    doc = SCHEMAS[schema][0]()
    n = 0
    for path, v in leaves(doc):
        if isinstance(v, (bool, int, float)):
            assert_names(schema, put(doc, path, str(v).lower()), dotted(path))
            n += 1
    assert n > 10


@pytest.mark.parametrize("schema", sorted(SCHEMAS))
def test_an_unknown_key_is_named_at_every_level(schema):
    doc = SCHEMAS[schema][0]()
    n = 0
    for t in tables(doc):
        if t in MAPS:
            continue
        for bogus in ("ktt", "Kpp", "extra_key"):
            bad = copy.deepcopy(doc)
            x = bad
            for p in t:
                x = x[p]
            x[bogus] = 1
            assert_names(schema, bad, dotted(t + (bogus,)))
            n += 1
    print(f"{schema}: unknown keys refused at {n // 3} levels")


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_property_a_random_key_with_a_random_bad_value_is_named(data):
    """Hypothesis: any schema, any key, a wrong value of any kind (wrong type, or, for a number,
    a string/list/dict/bool), at any depth: always a ConfigError naming that key."""
    schema = data.draw(st.sampled_from(sorted(SCHEMAS)))
    doc = SCHEMAS[schema][0]()
    path, v = data.draw(st.sampled_from(list(leaves(doc))))
    if isinstance(v, bool):
        bad = st.one_of(st.text(min_size=1).filter(lambda s: s.lower() not in
                        ("true", "false", "1", "0", "yes", "no", "on", "off", "t", "f", "y", "n")),
                        st.lists(st.booleans(), min_size=1), st.integers(2, 10**9))
    elif isinstance(v, (int, float)):
        bad = st.one_of(st.text().filter(lambda s: not _numeric(s)), st.lists(st.floats(), min_size=1),
                        st.dictionaries(st.text(max_size=3), st.integers(), min_size=1))
    elif isinstance(v, str):
        bad = st.one_of(st.integers(), st.floats(allow_nan=False), st.lists(st.text(), min_size=1),
                        st.dictionaries(st.text(max_size=3), st.text(), min_size=1))
    elif isinstance(v, list):
        bad = st.one_of(st.text(), st.integers(), st.dictionaries(st.text(max_size=3), st.integers(),
                                                                  min_size=1))
    else:
        bad = st.one_of(st.lists(st.integers(), min_size=1), st.dictionaries(st.text(max_size=3),
                                                                             st.integers(), min_size=1))
    assert_names(schema, put(doc, path, data.draw(bad)), dotted(path))


def _numeric(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def float_keys(schema: str):
    doc = SCHEMAS[schema][0]()
    return [p for p, v in leaves(doc) if isinstance(v, float) or
            (isinstance(v, int) and not isinstance(v, bool) and p[-1] in _FLOAT_INTS)]


_FLOAT_INTS = {"sample_rate_hz"}   # floats written as integers in mcu5x.toml


def nonfinite_misses(schema: str) -> list[str]:
    """Float keys where nan, inf or -inf is accepted, or refused without naming the key."""
    doc = SCHEMAS[schema][0]()
    parse = SCHEMAS[schema][1]
    miss = []
    for path in float_keys(schema):
        for w in (math.nan, math.inf, -math.inf):
            try:
                parse(put(doc, path, w))
            except ConfigError as exc:
                if dotted(path) not in exc.oneline():
                    miss.append(f"{dotted(path)}={w} (refused as {exc.oneline().split(': ')[1]})")
                continue
            miss.append(f"{dotted(path)}={w} accepted")
    return miss


def test_agent_nonfinite_numbers_are_refused_naming_the_key():
    miss = nonfinite_misses("agent")
    print("\n".join(miss))
    assert miss == []


def test_machine_nonfinite_numbers_are_refused_naming_the_key():
    miss = nonfinite_misses("machine")
    print("\n".join(miss))
    assert miss == []


def test_cloud_nonfinite_numbers_are_refused_naming_the_key():
    miss = nonfinite_misses("cloud")
    print("\n".join(miss))
    assert miss == []
