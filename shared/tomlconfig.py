"""Loading a TOML configuration into a pydantic model once; every mistake is one line naming it."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from .errors import ConfigError
from .machine import describe, read_text, validate_strict

M = TypeVar("M", bound=BaseModel)


def parse(model: type[M], data: dict, source: str, base_dir: str, example: str) -> M:
    """Validate ``data`` (relative paths resolve against ``base_dir``, which is not a key)."""
    if "base_dir" in data:
        raise ConfigError(f"{source}: base_dir: unknown key (a typo?)", hint=f"see {example}")
    try:
        return validate_strict(model, {**data, "base_dir": base_dir})
    except ValidationError as exc:
        raise ConfigError(describe(exc, source),
                          hint=f"fix the named key; see {example} for every key") from None


def load(model: type[M], path: str | Path, what: str, example: str) -> M:
    """Read and validate a TOML file; missing file, bad TOML and bad values are ConfigErrors."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} {str(path)!r} not found", hint=f"give a TOML file, e.g. {example}")
    try:
        data = tomllib.loads(read_text(p, what))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}",
                          hint="check quoting and brackets at the position given") from None
    return parse(model, data, str(p), str(p.parent), example)
