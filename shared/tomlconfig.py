"""TOML files validated once into strict pydantic models; every mistake is one line naming it.

One reading for every file a person writes: the machine file (:mod:`machdr.shared.machine`),
agent.toml and cloud.toml (their ``config`` modules), the simulator's gains files. Their tables
subclass :class:`Strict` (unknown keys, NaN and infinity refused, frozen); values are validated
strictly (a quoted number ``kt = "0.5"`` is a mistake, not 0.5).
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class Strict(BaseModel):
    """A table of a configuration file: unknown keys and non-finite numbers are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def read_text(path: Path, what: str) -> str:
    """A UTF-8 text file's contents; unreadable or binary files are ConfigErrors."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{what} {str(path)!r} is not UTF-8 text",
                          hint="give the TOML file itself, saved as UTF-8") from None
    except OSError as exc:
        raise ConfigError(f"{what} {str(path)!r} cannot be read: {exc.strerror}",
                          hint="check the path and its permissions") from None


def loads(text: str, source: str) -> dict:
    """Decode TOML; a syntax error is a ConfigError naming ``source`` and the position."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}",
                          hint="check quoting and brackets at the position given") from None


def _loc(err: dict) -> str:
    return ".".join(str(p) for p in err["loc"]) or "(top level)"


def describe_invalid(exc: ValidationError, source: str) -> str:
    """One line naming file, key, value and what is allowed, for the most telling error.

    Unknown keys come first: a typo (``ktt = 1``) also makes the real key look missing.
    """
    errs = sorted(exc.errors(), key=lambda e: {"extra_forbidden": 0, "missing": 2}.get(e["type"], 1))
    err, more = errs[0], len(errs) - 1
    tail = f" (and {more} more)" if more else ""
    if err["type"] == "extra_forbidden":
        return f"{source}: {_loc(err)}: unknown key (a typo?){tail}"
    if err["type"] == "missing":
        return f"{source}: {_loc(err)}: required key is missing{tail}"
    if err["type"] == "value_error":   # a cross-key rule of a table: its message names the keys
        where = f"{_loc(err)}: " if err["loc"] else ""
        return f"{source}: {where}{err['msg'].removeprefix('Value error, ')}{tail}"
    value = err.get("input")
    shown = repr(value) if not isinstance(value, dict) else "{...}"
    return f"{source}: {_loc(err)} = {shown}: {err['msg']}{tail}"


def validate_strict(model: type[M], data: dict) -> M:
    """Validate a decoded TOML table strictly: a quoted number (``kt = "0.5"``) is a mistake.

    Through JSON so that arrays may fill tuple fields and strings path fields, as in a file.
    """
    return model.model_validate_json(json.dumps(data, default=_no_dates), strict=True)


def _no_dates(obj):
    """json.dumps default: a TOML date or time is no value of any of our keys."""
    return {"<a TOML date/time, not allowed here>": str(obj)}


def validate(model: type[M], data: dict, source: str, hint: str | None = None) -> M:
    """:func:`validate_strict`, a failure as a one-line ConfigError (with ``hint`` if given)."""
    try:
        return validate_strict(model, data)
    except ValidationError as exc:
        raise ConfigError(describe_invalid(exc, source), hint=hint) from None


def parse(model: type[M], data: dict, source: str, base_dir: str, example: str) -> M:
    """Validate ``data`` (relative paths resolve against ``base_dir``, which is not a key)."""
    if "base_dir" in data:
        raise ConfigError(f"{source}: base_dir: unknown key (a typo?)", hint=f"see {example}")
    return validate(model, {**data, "base_dir": base_dir}, source,
                    hint=f"fix the named key; see {example} for every key")


def load(model: type[M], path: str | Path, what: str, example: str) -> M:
    """Read and validate a TOML file; missing file, bad TOML and bad values are ConfigErrors."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} {str(path)!r} not found", hint=f"give a TOML file, e.g. {example}")
    return parse(model, loads(read_text(p, what), str(p)), str(p), str(p.parent), example)
