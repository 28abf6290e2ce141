"""Zenoh key expressions: the only module that spells them.

Layout (``<m>`` machine id, ``<a>`` axis, ``<cid>`` capture id)::

    machdr/<m>/capture/<a>/<cid>/manifest      CaptureManifest (JSON)
    machdr/<m>/capture/<a>/<cid>/chunk/<n>     raw file bytes, CaptureChunk in the attachment
    machdr/<m>/ack/capture/<cid>               CaptureAck from the cloud
    machdr/<m>/recommendation/<group>          tuning recommendation for a sync group
    machdr/<m>/monitor/<a>                     monitoring samples of one axis
    machdr/<m>/status                          agent status
    machdr/<m>/audit/<change_id>               AuditReport from the agent
    machdr/<m>/ack/audit/<change_id>           the cloud's ack of an audit report
    machdr/alive/<m>                           liveliness token of a running agent
    machdr/svc/<m>/<what>                      cloud queryables (gains, model, history, ...)
    machdr/<m>/agent/<what>                    agent queryables (apply, capture, pending, status)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import ConfigError

ROOT = "machdr"
_SEGMENT = re.compile(r"^[A-Za-z0-9_-]+$")


def _seg(value: str, what: str) -> str:
    """A literal key segment; wildcards and separators are refused so nothing matches by accident."""
    if not isinstance(value, str) or not _SEGMENT.match(value):
        raise ConfigError(f"{what} {value!r} cannot be used in a Zenoh key",
                          hint="use letters, digits, '_' and '-' only")
    return value


def check_id(value: str, what: str = "machine id") -> str:
    """Refuse an id that cannot be a key segment (as every key built here would), in one line."""
    return _seg(value, what)


def _sel(value: str, what: str) -> str:
    """A segment that may also be the single-segment wildcard ``*``."""
    return value if value == "*" else _seg(value, what)


# --- captures ----------------------------------------------------------------------------------

def capture_prefix(machine: str, axis: str, capture_id: str) -> str:
    return (f"{ROOT}/{_seg(machine, 'machine id')}/capture/{_seg(axis, 'axis')}/"
            f"{_seg(capture_id, 'capture id')}")


def capture_manifest(machine: str, axis: str, capture_id: str) -> str:
    return f"{capture_prefix(machine, axis, capture_id)}/manifest"


def capture_chunk(machine: str, axis: str, capture_id: str, index: int) -> str:
    return f"{capture_prefix(machine, axis, capture_id)}/chunk/{int(index)}"


def captures(machine: str = "*") -> str:
    """Every manifest and chunk of one machine (default: all machines)."""
    return f"{ROOT}/{_sel(machine, 'machine id')}/capture/**"


def capture_ack(machine: str, capture_id: str) -> str:
    return f"{ROOT}/{_seg(machine, 'machine id')}/ack/capture/{_sel(capture_id, 'capture id')}"


def capture_acks(machine: str = "*") -> str:
    return f"{ROOT}/{_sel(machine, 'machine id')}/ack/capture/*"


# --- later steps ---------------------------------------------------------------------------------

def recommendation(machine: str, group: str = "*") -> str:
    return f"{ROOT}/{_seg(machine, 'machine id')}/recommendation/{_sel(group, 'group')}"


def monitor(machine: str, axis: str = "*") -> str:
    return f"{ROOT}/{_sel(machine, 'machine id')}/monitor/{_sel(axis, 'axis')}"


def status(machine: str = "*") -> str:
    return f"{ROOT}/{_sel(machine, 'machine id')}/status"


def alive(machine: str = "*") -> str:
    return f"{ROOT}/alive/{_sel(machine, 'machine id')}"


def audit(machine: str, change_id: str) -> str:
    return f"{ROOT}/{_seg(machine, 'machine id')}/audit/{_seg(change_id, 'change id')}"


def audits(machine: str = "*") -> str:
    return f"{ROOT}/{_sel(machine, 'machine id')}/audit/*"


def audit_ack(machine: str, change_id: str = "*") -> str:
    return f"{ROOT}/{_seg(machine, 'machine id')}/ack/audit/{_sel(change_id, 'change id')}"


def recommendations(machine: str = "*") -> str:
    return f"{ROOT}/{_sel(machine, 'machine id')}/recommendation/*"


def agent_request(machine: str, what: str) -> str:
    """Queryable of a running agent: ``apply`` (approve a pending recommendation), ``capture``,
    ``pending``, ``status``. Payload and reply are JSON; the agent runs its own checks."""
    return f"{ROOT}/{_seg(machine, 'machine id')}/agent/{_seg(what, 'request')}"


def service(machine: str, what: str) -> str:
    return f"{ROOT}/svc/{_sel(machine, 'machine id')}/{_seg(what, 'service')}"


# --- parsing -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CaptureKey:
    """A parsed capture key: ``part`` is "manifest" or "chunk" (then ``index`` is set)."""

    machine: str
    axis: str
    capture_id: str
    part: str
    index: int | None = None


def parse_capture(key: str) -> CaptureKey | None:
    """The parts of a manifest or chunk key, or None for any other key."""
    p = str(key).split("/")
    if len(p) < 6 or p[0] != ROOT or p[2] != "capture":
        return None
    if len(p) == 6 and p[5] == "manifest":
        return CaptureKey(p[1], p[3], p[4], "manifest")
    if len(p) == 7 and p[5] == "chunk" and p[6].isdigit():
        return CaptureKey(p[1], p[3], p[4], "chunk", int(p[6]))
    return None
