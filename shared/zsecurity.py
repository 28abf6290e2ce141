"""Zenoh transport security: TLS with mutual authentication, access control, role config files.

The three roles' configs live in ``deploy/zenoh/{router,agent,monitor}.json5`` (see its README).
They are JSON5 as Zenoh reads it, with two additions resolved here, before Zenoh sees the text:

- ``${NAME}`` placeholders inside strings (endpoints, credential paths): every placeholder must be
  given a value and every given value must be used, so a typo is an error, never ignored;
- ``// @each machine`` ... ``// @end`` line blocks, repeated once per item with ``${MACHINE}``
  replaced (per-machine ACL rules: Zenoh 1.10's ACL has no per-subject variables).

Zenoh then parses the result and refuses unknown keys (``zenoh.Config.from_json5``). Nothing here
reads key material: configs carry file *paths* only, so a config may be logged (see
:func:`summary`), but the files it names are secrets.

Facts verified with eclipse-zenoh 1.10.2 (tests/reliability/test_security.py):
``transport/link/tls/{root_ca_certificate, listen_certificate, listen_private_key,
connect_certificate, connect_private_key, enable_mtls}``. A client presents its certificate only
with ``enable_mtls: true`` on its own side too; ``connect_*`` alone is silently not sent.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import zenoh
from pydantic import BaseModel, Field

from .errors import ConfigError, describe
from .topics import _seg

DEPLOY_DIR = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
ROLES = ("router", "agent", "monitor")

_PLACEHOLDER = re.compile(r"\$\{([A-Z][A-Z0-9_]*)\}")
_EACH = re.compile(r"^\s*//\s*@each\s+([a-z][a-z0-9_]*)\s*$")
_END = re.compile(r"^\s*//\s*@end\s*$")
_HOSTPORT = re.compile(r"^[A-Za-z0-9_.\-]+:[0-9]{1,5}$|^\[[0-9A-Fa-f:]+\]:[0-9]{1,5}$")
# Subject properties Zenoh 1.10 matches on; a subject with none of them matches every link.
_SUBJECT_KEYS = ("interfaces", "cert_common_names", "usernames", "link_protocols", "zids")


class SecurityConfigError(ConfigError):
    """A role config or a credential file is missing, incomplete or invalid."""

    hint = "see deploy/zenoh/README.md for the placeholders and how to make the certificates"


# --- adding TLS / ACL to a config ----------------------------------------------------------------

def _existing(path: str | Path, key: str) -> str:
    p = Path(path)
    if not p.is_file():
        raise SecurityConfigError(f"transport/link/tls/{key}: no such file: {p}")
    return str(p)


def add_tls(config: zenoh.Config, ca: str | Path, cert: str | Path, key: str | Path, *,
            listen: bool = False, connect: bool = True, tls_only: bool = True) -> zenoh.Config:
    """Add TLS with mutual authentication to ``config`` (modified and returned).

    ``ca`` verifies the other side; ``cert``/``key`` are this node's certificate and private key,
    used on links it accepts (``listen``) and/or opens (``connect``). ``tls_only`` restricts the
    node to TLS links (``transport/link/protocols = ["tls"]``), so no plain TCP listener is left.
    """
    tls: dict[str, object] = {"root_ca_certificate": _existing(ca, "root_ca_certificate"),
                              "enable_mtls": True, "close_link_on_expiration": True}
    if listen:
        tls["listen_certificate"] = _existing(cert, "listen_certificate")
        tls["listen_private_key"] = _existing(key, "listen_private_key")
    if connect:
        tls["connect_certificate"] = _existing(cert, "connect_certificate")
        tls["connect_private_key"] = _existing(key, "connect_private_key")
    config.insert_json5("transport/link/tls", json.dumps(tls))
    if tls_only:
        config.insert_json5("transport/link/protocols", json.dumps(["tls"]))
    return config


def add_access_control(config: zenoh.Config, access_control: Mapping) -> zenoh.Config:
    """Set the ``access_control`` section (enabled, default_permission, rules, subjects,
    policies) of a router's config; Zenoh refuses unknown fields and message names."""
    try:
        config.insert_json5("access_control", json.dumps(dict(access_control)))
    except zenoh.ZError as exc:
        raise SecurityConfigError(f"access_control: {_why(exc)}") from None
    return config


# --- role config files ---------------------------------------------------------------------------

def role_path(role: str) -> Path:
    if role not in ROLES:
        raise SecurityConfigError(f"unknown Zenoh role {role!r}", hint=f"use one of {', '.join(ROLES)}")
    return DEPLOY_DIR / f"{role}.json5"


def _item(name: str, item: str) -> str:
    if name == "upstream":
        if not isinstance(item, str) or not _HOSTPORT.match(item):
            raise SecurityConfigError(f"upstream {item!r} is not host:port")
        return item
    return _seg(item, name)  # letters, digits, '_' and '-' only: safe in keys and CNs


def _expand_each(text: str, each: Mapping[str, Iterable[str]], source: str) -> str:
    out: list[str] = []
    block: list[str] | None = None
    name = ""
    used: set[str] = set()
    for n, line in enumerate(text.splitlines(), 1):
        if (m := _EACH.match(line)) is not None:
            if block is not None:
                raise SecurityConfigError(f"{source}:{n}: nested '// @each'")
            block, name = [], m.group(1)
            if name not in each:
                raise SecurityConfigError(f"{source}:{n}: no list given for '// @each {name}'",
                                          hint=f"give the list, possibly empty: each={{'{name}': [...]}} "
                                               f"or --each {name}=a,b")
            used.add(name)
        elif _END.match(line):
            if block is None:
                raise SecurityConfigError(f"{source}:{n}: '// @end' without '// @each'")
            token = "${" + name.upper() + "}"
            for item in each[name]:
                value = _item(name, item)
                out.extend(b.replace(token, value) for b in block)
            block = None
        elif block is not None:
            block.append(line)
        else:
            out.append(line)
    if block is not None:
        raise SecurityConfigError(f"{source}: '// @each {name}' without '// @end'")
    if unused := set(each) - used:
        raise SecurityConfigError(f"{source}: no '// @each' block for {', '.join(sorted(unused))}")
    return "\n".join(out) + "\n"


def render_role(path: str | Path, values: Mapping[str, object],
                each: Mapping[str, Iterable[str]] | None = None) -> str:
    """The role file's JSON5 text with its blocks repeated and placeholders substituted."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SecurityConfigError(f"cannot read {path}: {exc.strerror}") from None
    text = _expand_each(text, each or {}, path.name)
    wanted = set(_PLACEHOLDER.findall(text))
    given = set(values)
    if missing := wanted - given:
        raise SecurityConfigError(f"{path.name}: no value for placeholder(s) "
                                  + ", ".join("${" + m + "}" for m in sorted(missing)))
    if extra := given - wanted:
        raise SecurityConfigError(f"{path.name}: unknown placeholder(s) {', '.join(sorted(extra))}")
    # Placeholders only appear inside JSON strings: escape the value as a JSON string body.
    return _PLACEHOLDER.sub(lambda m: json.dumps(str(values[m.group(1)]))[1:-1], text)


def load_role(role_or_path: str | Path, values: Mapping[str, object],
              each: Mapping[str, Iterable[str]] | None = None) -> zenoh.Config:
    """A ``zenoh.Config`` from a role file (``"router"``, ``"agent"``, ``"monitor"`` or a path).

    Credential files named in ``transport/link/tls`` must exist; Zenoh refuses unknown keys.
    """
    path = role_path(role_or_path) if str(role_or_path) in ROLES else Path(role_or_path)
    text = render_role(path, values, each)
    try:
        config = zenoh.Config.from_json5(text)
    except zenoh.ZError as exc:
        raise SecurityConfigError(f"{path.name}: {_why(exc)}") from None
    _check_subjects(json.loads(config.get_json("access_control")), path.name)
    tls = json.loads(config.get_json("transport/link/tls"))
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key",
                "connect_certificate", "connect_private_key"):
        if tls.get(key):
            _existing(tls[key], key)
    return config


def _check_subjects(acl: dict, source: str) -> None:
    """Refuse a subject that constrains nothing: Zenoh would apply its rules to every link."""
    for s in (acl.get("subjects") or []) if acl.get("enabled") else []:
        if not any(s.get(k) for k in _SUBJECT_KEYS):
            raise SecurityConfigError(f"{source}: access_control subject {s.get('id')!r} names no "
                                      "certificate, user or interface, so it would match every link")


def summary(config: zenoh.Config) -> dict:
    """What may be logged or written to MCAP metadata about a session's security: mode,
    endpoints, TLS switches and which credential files are configured (names only, never
    contents), and the ACL's size. Passwords never appear."""
    get = lambda k: json.loads(config.get_json(k))  # noqa: E731
    tls = get("transport/link/tls")
    acl = get("access_control")
    return {
        "mode": get("mode"),
        "listen": get("listen/endpoints"),
        "connect": get("connect/endpoints"),
        "protocols": get("transport/link/protocols"),
        "mtls": bool(tls.get("enable_mtls")),
        "credentials": sorted(k for k in ("root_ca_certificate", "listen_certificate", "listen_private_key",
                                          "connect_certificate", "connect_private_key") if tls.get(k)),
        "usrpwd": bool(get("transport/auth/usrpwd").get("user")),
        "acl": {"enabled": bool(acl.get("enabled")), "default": acl.get("default_permission"),
                "rules": len(acl.get("rules") or []), "policies": len(acl.get("policies") or [])},
    }


def _why(exc: Exception) -> str:
    return str(exc).split(" at /")[0]  # drop the Rust source location


if __name__ == "__main__":  # render a role for zenohd or review: python -m machdr.shared.zsecurity
    import argparse
    import sys

    ap = argparse.ArgumentParser(description="Render a Machine Dr. Zenoh role config (JSON5)")
    ap.add_argument("role", help="router | agent | monitor | path to a .json5 file")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--each", action="append", default=[], metavar="NAME=a,b,c")
    a = ap.parse_args()
    try:
        vals = dict(s.split("=", 1) for s in a.set)
        lists = {k: [x for x in v.split(",") if x] for k, v in (s.split("=", 1) for s in a.each)}
        p = role_path(a.role) if a.role in ROLES else Path(a.role)
        sys.stdout.write(render_role(p, vals, lists))
    except (SecurityConfigError, ValueError) as exc:
        print(describe(exc), file=sys.stderr)
        sys.exit(1)


class RoleFile(BaseModel):
    """Config fields (agent.toml and cloud.toml ``[zenoh]``) naming a role file and its values."""

    role_file: str | None = Field(None, description="a Zenoh role config (TLS with mutual "
                                  "authentication, access control), e.g. deploy/zenoh/agent.json5; "
                                  "replaces the plain endpoints")
    role_values: dict[str, str] = Field({}, description="${NAME} placeholders of the role file")
    role_each: dict[str, list[str]] = Field({}, description="@each lists of a router role file")

    def role_config(self, resolve) -> zenoh.Config | None:
        """The role file's zenoh.Config with placeholders filled (None without a role file);
        ``resolve`` turns a relative path into one relative to the config file."""
        if not self.role_file:
            return None
        p = self.role_file if self.role_file in ROLES else resolve(self.role_file)
        return load_role(p, self.role_values, self.role_each or None)
