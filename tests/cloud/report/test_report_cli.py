"""`report MACHINE_ID --out DIR --data-dir DIR` as registered on a typer app (machdr-cloud
registers it with ``report.register(app)``); errors are one line with a hint, exit 1."""

from __future__ import annotations

from pathlib import Path

import pytest
import typer

from machdr.cloud import report
from machdr.shared.clitools import main_of

pytestmark = pytest.mark.slow


@pytest.fixture
def cli():
    app = typer.Typer(no_args_is_help=True, add_completion=False)

    @app.callback()
    def _root() -> None:   # a group, as machdr-cloud is (not a single-command app)
        pass

    report.register(app)
    return main_of(app, "machdr-cloud")


def test_report_command_writes_the_page_and_prints_its_path(cli, tuned, tmp_path, capsys):
    out = tmp_path / "rep"
    cli(["report", "mcu5x", "--out", str(out), "--data-dir", str(tuned["data_dir"])])
    printed = capsys.readouterr().out.strip()
    assert Path(printed) == out / "report.html" and Path(printed).is_file()
    assert len(list(out.glob("*.png"))) == 13


def test_report_command_without_history_is_one_line_with_a_hint(cli, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli(["report", "mcu5x", "--out", str(tmp_path / "o"), "--data-dir", str(tmp_path)])
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no history database" in err and "hint:" in err
    assert not (tmp_path / "history.db").exists()   # a report never creates a database


def test_report_command_refuses_an_unknown_circle_source(cli, tuned, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli(["report", "mcu5x", "--out", str(tmp_path), "--data-dir", str(tuned["data_dir"]),
             "--circle", "guess"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "guess" in err and "hint:" in err   # a usage error
