"""Every command line in README.md and docs/ parses against the real CLIs (so the docs cannot rot),
and the ones that need no running daemon are run for real."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import typer

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PROGS = ("machdr-agent", "machdr-cloud", "machdr-sim")


def _apps():
    from machdr.agent.cli import app as agent
    from machdr.cloud.cli import app as cloud
    from machdr.simulator.cli import app as sim
    return {"machdr-agent": agent, "machdr-cloud": cloud, "machdr-sim": sim}


def command_lines() -> list[tuple[str, str]]:
    """(doc, line) for each machdr-* command in a code block (fenced or indented)."""
    out = []
    for doc in DOCS:
        text = doc.read_text()
        blocks = re.findall(r"```[a-z]*\n(.*?)```", text, re.S)
        blocks += re.findall(r"((?:\n    [^\n]*)+)", text)
        for block in blocks:
            joined = re.sub(r"\\\n\s*", " ", block)
            for line in joined.splitlines():
                line = line.strip().split("  #")[0].strip()
                if line.split(" ", 1)[0] in PROGS:   # not output lines ("machdr-sim: error: ...")
                    out.append((doc.name, line))
    return sorted(set(out))


def _concrete(line: str) -> list[str]:
    """Placeholders (<...>, UPPER_CASE ids) become sample values so the parser can check options."""
    line = re.sub(r"<[^>]+>", "x", line)
    return shlex.split(line)


LINES = command_lines()


def test_the_docs_show_commands_of_every_program():
    progs = {line.split()[0] for _, line in LINES}
    assert progs == set(PROGS), progs
    assert len(LINES) >= 12


def _synopsis(line: str) -> bool:
    """A usage pattern (``[--opt X]``, ``a|b``, ``...``) rather than a literal command."""
    return any(t in line for t in ("[", "|", "..."))


@pytest.mark.parametrize("doc,line", LINES, ids=[f"{d}:{ln[:60]}" for d, ln in LINES])
def test_command_line_parses(doc, line):
    args = _concrete(line) if not _synopsis(line) else line.split()
    cmd = typer.main.get_command(_apps()[args[0]])
    ctx = cmd.make_context(args[0], [], resilient_parsing=True)
    sub = cmd.get_command(ctx, args[1])
    assert sub is not None, f"{doc}: unknown command {args[1]!r} in {line!r}"
    if _synopsis(line):   # every option the synopsis names exists
        known = {o for p in sub.params for o in getattr(p, "opts", []) + getattr(p, "secondary_opts", [])}
        named = set(re.findall(r"(?<![\w-])(--?[a-z][a-z0-9-]*)", line.split(None, 2)[-1]))
        assert named <= known, f"{doc}: {sorted(named - known)} not options of {args[1]}"
        return
    sub.make_context(args[1], args[2:], parent=ctx, resilient_parsing=False)


RUNNABLE = [ln for _, ln in LINES if ln.startswith(("machdr-sim margins", "machdr-sim frf",
                                                     "machdr-sim circle", "machdr-cloud tune"))
            and ".mcap" not in ln]   # capture files are the user's (parsed above, not run)


@pytest.mark.slow
@pytest.mark.parametrize("line", RUNNABLE)
def test_runnable_command_lines_run(line):
    args = _concrete(line)
    r = subprocess.run([str(BIN / args[0]), *args[1:]], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    if "--json" in args:
        json.loads(r.stdout)
