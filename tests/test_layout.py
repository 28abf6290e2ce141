"""The tests mirror the packages and import their helpers one way (tests/__init__.py):
every test folder is a package, each top-level folder is a package's (or a cross-cutting area),
and no test or benchmark edits sys.path to find a helper."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
PACKAGES = {"agent", "cloud", "shared", "simulator"}      # tests/<package>/ tests machdr.<package>
CROSS = {"reliability"}                                    # across packages: bad input, faults
DATA = {"data"}                                            # golden files, no code


def _folders() -> list[Path]:
    return sorted(p for p in TESTS.rglob("*") if p.is_dir() and p.name != "__pycache__"
                  and not {"data", "__pycache__"} & set(p.relative_to(TESTS).parts))


def test_every_test_folder_is_a_package():
    missing = [str(p.relative_to(ROOT)) for p in [TESTS, *_folders()] if not (p / "__init__.py").is_file()]
    assert missing == [], f"add an empty __init__.py to {missing} (see tests/__init__.py)"


def test_top_level_folders_mirror_the_packages():
    top = {p.name for p in TESTS.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert top <= PACKAGES | CROSS | DATA, top - PACKAGES - CROSS - DATA
    assert PACKAGES <= top


def _edits_sys_path(tree: ast.AST) -> list[int]:
    """Lines that change sys.path (sys.path.insert/append/extend/..., or assign to it)."""
    out = []
    for node in ast.walk(tree):
        target = None
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            target = node.func.value
        elif isinstance(node, (ast.Assign, ast.AugAssign)):
            target = node.targets[0] if isinstance(node, ast.Assign) else node.target
        if (isinstance(target, ast.Attribute) and target.attr == "path"
                and isinstance(target.value, ast.Name) and target.value.id == "sys"):
            out.append(node.lineno)
    return sorted(out)


def test_nothing_edits_sys_path():
    hits = []
    for p in sorted([*TESTS.rglob("*.py"), *(ROOT / "bench").rglob("*.py")]):
        hits += [f"{p.relative_to(ROOT)}:{n}" for n in _edits_sys_path(ast.parse(p.read_text(), str(p)))]
    assert hits == [], f"import helpers as tests.<area>.<module> instead: {hits}"


def test_the_sys_path_check_sees_an_edit():
    code = "import sys\nsys.path.insert(0, 'x')\nsys.path += ['y']\nsys.path = []\nprint(sys.path)\n"
    assert _edits_sys_path(ast.parse(code)) == [2, 3, 4]
