"""CLI plumbing shared by the three console scripts: one-line errors, --debug, JSON output."""

from __future__ import annotations

import json
import math
import sys
from typing import Any

import typer

from .errors import MachdrError
from .jsonsafe import plain

_debug = {"on": False}


def set_debug(on: bool) -> None:
    _debug["on"] = on


def emit_json(obj: Any) -> None:
    """Print one JSON document on stdout."""
    sys.stdout.write(json.dumps(plain(obj), indent=None) + "\n")


def main_of(app: typer.Typer, prog: str):
    """A console-script entry point that turns MachdrError into one line on stderr, exit 1."""

    def main(argv: list[str] | None = None) -> None:
        try:
            rc = app(args=argv, prog_name=prog, standalone_mode=False)
            if isinstance(rc, int) and rc:   # typer.Exit(code) comes back as a return value
                raise SystemExit(rc)
        except MachdrError as exc:
            if _debug["on"]:
                raise
            typer.echo(f"{prog}: error: {exc.oneline()}", err=True)
            raise SystemExit(1) from None
        except typer.Exit as exc:
            raise SystemExit(exc.exit_code) from None
        except typer.Abort:
            typer.echo(f"{prog}: aborted", err=True)
            raise SystemExit(130) from None
        except Exception as exc:  # usage errors (typer vendors click) and anything unexpected
            if hasattr(exc, "show") and isinstance(getattr(exc, "exit_code", None), int):
                msg = " ".join(exc.format_message().split())
                typer.echo(f"{prog}: error: {msg} (hint: see '{prog} --help')", err=True)
                raise SystemExit(exc.exit_code) from None
            if _debug["on"]:
                raise
            typer.echo(f"{prog}: internal error: {type(exc).__name__}: {exc} "
                       "(hint: rerun with --debug and report the traceback)", err=True)
            raise SystemExit(1) from None

    return main


def finite(value: float | None) -> float | None:
    """Typer callback: refuse inf and nan (click's ranges let them through)."""
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"{value} is not a finite number")
    return value


def debug_option() -> Any:
    return typer.Option("--debug", help="Show tracebacks instead of one-line errors.")
