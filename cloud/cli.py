"""`machdr-cloud`: the cloud service command line."""

from __future__ import annotations

from typing import Annotated

import typer

from machdr.shared.clitools import debug_option, main_of, set_debug

app = typer.Typer(no_args_is_help=True, add_completion=False, help="Machine Dr. cloud service.")


@app.callback()
def _root(debug: Annotated[bool, debug_option()] = False) -> None:
    set_debug(debug)


@app.command()
def version() -> None:
    """Print the installed version."""
    from importlib.metadata import version as v
    typer.echo(v("machdr"))


main = main_of(app, "machdr-cloud")
