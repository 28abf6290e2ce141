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
        raise typer.BadParameter(_not_finite(value))
    return value


def _not_finite(value: float) -> str:
    return "'nan' is not a number" if math.isnan(value) else f"{value} is not a finite number"


def number(lo: float | None = None, hi: float | None = None):
    """A typer ``parser`` for a float option: a number, finite, then within [lo, hi].

    typer's own range check answers ``--duration-s nan`` with "should be less than or equal to
    600" (nan fails every comparison); this says what is wrong. Use :func:`number_option`,
    which also gives typer the range for the help text.
    """
    def parse(text) -> float:
        if isinstance(text, (int, float)) and not isinstance(text, bool):
            value = float(text)
        else:
            try:
                value = float(str(text).strip())
            except ValueError:
                raise typer.BadParameter(f"{str(text)!r} is not a number") from None
        if not math.isfinite(value):
            raise typer.BadParameter(_not_finite(value))
        if lo is not None and value < lo:
            raise typer.BadParameter(f"{value:g} is below the minimum {lo:g}")
        if hi is not None and value > hi:
            raise typer.BadParameter(f"{value:g} is above the maximum {hi:g}")
        return value
    return parse


def number_option(*decls: str, min: float | None = None, max: float | None = None, **kw) -> Any:
    """``typer.Option`` for a finite float in [min, max] (the range shows in --help)."""
    return typer.Option(*decls, min=min, max=max, parser=number(min, max), **kw)


def debug_option() -> Any:
    return typer.Option("--debug", help="Show tracebacks instead of one-line errors.")
