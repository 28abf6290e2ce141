"""One definition per concept and no import cycles, read off the source (ast, no imports run).

The servo settings, the axis model, the results of identification and tuning each have one type
in the module that owns it; a second class of the same name anywhere in the packages, or a module
importing (directly or not) one that imports it back, fails here.
"""

from __future__ import annotations

import ast
import functools
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"agent": "machdr.agent", "cloud": "machdr.cloud", "shared": "machdr.shared",
            "simulator": "machdr.simulator"}

# concept -> the one module that defines it
OWNERS = {
    "Gains": "machdr.shared.gains",
    "GainArray": "machdr.shared.gains",
    "AxisModel": "machdr.shared.axismodel",
    "Drive": "machdr.shared.model",
    "Identification": "machdr.cloud.identification",
    "MachineDesign": "machdr.cloud.design",
    "AxisDesign": "machdr.cloud.design",
    "Recommendation": "machdr.shared.recommendation",
    "Infeasible": "machdr.shared.recommendation",
    "LoopPrediction": "machdr.shared.recommendation",
    "Plant": "machdr.shared.machine",              # the machine file's [plant] table
    "DiscretePlant": "machdr.simulator.engine",
    "Constraints": "machdr.cloud.tune",            # tuning thresholds
    "SafetyLimits": "machdr.agent.config",         # [limits]: the capture envelope's settings
    "DriveLimits": "machdr.simulator.engine",      # the simulated drive's clamp and trips
    "Strict": "machdr.shared.tomlconfig",          # a configuration file's table
    "ZenohSection": "machdr.shared.zconf",         # [zenoh] of every config file
}
# type aliases (``Loop = Literal[...]``) -> the one module that defines them
ALIASES = {"Loop": "machdr.shared.model", "Action": "machdr.shared.recommendation"}
# names that once meant several things and must not come back (_Strict: one per config module;
# ACTIONS: the audit log's own copy of the Action literal)
RETIRED = ("Limits", "DriverComponent", "_Strict", "ACTIONS")


def _modules() -> dict[str, Path]:
    out = {}
    for folder, pkg in PACKAGES.items():
        for p in (ROOT / folder).rglob("*.py"):
            rel = p.relative_to(ROOT / folder).with_suffix("")
            parts = [x for x in rel.parts if x != "__init__"]
            out[".".join([pkg, *parts])] = p
    return out


MODULES = _modules()


@functools.cache   # every test reads the same tree: parse each file once per run
def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), str(path))


def _definitions() -> dict[str, list[str]]:
    """Top-level class, type-alias and retired names -> modules defining them."""
    out: dict[str, list[str]] = defaultdict(list)
    for mod, path in MODULES.items():
        for node in _tree(path).body:
            if isinstance(node, ast.ClassDef):
                out[node.name].append(mod)
            elif isinstance(node, ast.Assign):
                for t in node.targets:
                    if isinstance(t, ast.Name) and (t.id in ALIASES or t.id in RETIRED):
                        out[t.id].append(mod)
    return out


def _imports(mod: str, path: Path) -> set[str]:
    """Modules of ours that ``mod`` imports at run time (TYPE_CHECKING blocks count too: a
    cycle that only type hints need is still a cycle in the design)."""
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                full = f"{target}.{alias.name}"
                out.add(full if full in MODULES else target)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m in MODULES and m != mod}


@pytest.mark.parametrize("name", sorted(OWNERS))
def test_each_concept_is_defined_once_where_it_belongs(name):
    assert _definitions().get(name) == [OWNERS[name]]


@pytest.mark.parametrize("name", sorted(ALIASES))
def test_each_alias_is_one_literal(name):
    assert _definitions().get(name) == [ALIASES[name]]


@pytest.mark.parametrize("name", RETIRED)
def test_ambiguous_names_are_gone(name):
    assert name not in _definitions(), f"{name} is defined in {_definitions()[name]}"


def test_no_module_digs_the_design_out_of_the_wire_payload():
    hits = [str(p.relative_to(ROOT)) for p in MODULES.values() if '"_doc"' in p.read_text()]
    assert hits == []


def test_no_import_cycle():
    graph = {m: _imports(m, p) for m, p in MODULES.items()}
    state: dict[str, int] = {}
    cycles = []

    def visit(m, stack):
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n, stack + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert cycles == [], "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_the_checker_sees_a_cycle_and_a_second_definition(tmp_path):
    """The checks above can fail: a two-module cycle and a duplicate class are found."""
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("from .b import X\nclass Gains: pass\n")
    b.write_text("from .a import Gains\nclass X: pass\n")
    global MODULES
    saved = MODULES
    MODULES = {**saved, "machdr.shared.a": a, "machdr.shared.b": b}
    try:
        assert _definitions()["Gains"] == ["machdr.shared.gains", "machdr.shared.a"] or \
            sorted(_definitions()["Gains"]) == sorted(["machdr.shared.gains", "machdr.shared.a"])
        with pytest.raises(AssertionError, match="import cycles"):
            test_no_import_cycle()
    finally:
        MODULES = saved
