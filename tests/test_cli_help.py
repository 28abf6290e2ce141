"""Every command of the three console scripts answers --help, and its text survives rendering
(a help string's "[daemon] state_dir" must not vanish as a rich markup tag)."""

from __future__ import annotations

import re

import pytest
import typer
from typer.testing import CliRunner

from machdr.agent.cli import app as agent_app
from machdr.cloud.cli import app as cloud_app
from machdr.simulator.cli import app as sim_app

APPS = {"machdr-agent": agent_app, "machdr-cloud": cloud_app, "machdr-sim": sim_app}


def commands():
    out = []
    for prog, app in APPS.items():
        group = typer.main.get_command(app)
        out.append((prog, [], group))
        for name, cmd in group.commands.items():
            out.append((prog, [name], cmd))
    return out


@pytest.mark.parametrize("prog,path,cmd", commands(), ids=lambda x: x if isinstance(x, str) else
                         " ".join(x) if isinstance(x, list) else "")
def test_help_renders_every_bracketed_word(prog, path, cmd):
    r = CliRunner().invoke(APPS[prog], [*path, "--help"], terminal_width=200, prog_name=prog)
    assert r.exit_code == 0 and "Usage:" in r.output, r.output
    texts = [cmd.help or ""] + [getattr(p, "help", "") or "" for p in cmd.params]
    flat = " ".join(r.output.split())
    for tag in {t for text in texts for t in re.findall(r"\[[a-z_.<>A-Z]+\]", text)}:
        assert tag in flat, f"{prog} {' '.join(path)} --help lost {tag}"


def test_there_are_commands_to_check():
    assert len(commands()) > 15
