"""Writing gains to the drive: all axes of a recommendation or none, read back, logged, reversible.

Write-ahead: an ``applying`` entry (old and new gains) is committed before the first write, so
after a crash the log says what may be half done; each axis is read back after its write, and any
mismatch or error restores every axis already touched (and reads that back too).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from machdr.shared.driver import Driver
from machdr.shared.errors import DriverError
from machdr.shared.gains import Gains
from machdr.shared.schedule import GainSchedule

from .audit import AuditLog

Settings = Gains | GainSchedule    # what one axis runs: one set, or settings along its travel


def as_dict(g: Settings | None) -> dict | None:
    return None if g is None else g.as_dict()


def read_settings(driver: Driver, axis: str) -> Settings:
    """The axis's schedule where it runs one (a control with ``read_schedule``), else its gains."""
    fn = getattr(driver, "read_schedule", None)
    sched = fn(axis) if fn is not None else None
    return sched if sched is not None else driver.read_gains(axis)


@dataclass
class ApplyResult:
    """What happened: ``applied`` all or nothing; ``change_ids`` of the audit entries written."""

    applied: bool
    reason: str = ""
    before: dict[str, Settings] = field(default_factory=dict)
    after: dict[str, Settings] = field(default_factory=dict)
    change_ids: list[str] = field(default_factory=list)


def _write_checked(driver: Driver, axis: str, gains: Settings) -> None:
    """Write one set or a schedule (every point), and read it back."""
    if isinstance(gains, GainSchedule):
        driver.write_schedule(axis, gains)
    else:
        driver.write_gains(axis, gains)
    back = read_settings(driver, axis)
    if type(back) is not type(gains) or not back.same(gains):
        raise DriverError(f"{axis}: read back {as_dict(back)} after writing {as_dict(gains)}")


def apply(driver: Driver, audit: AuditLog, targets: dict[str, Settings], *, rec_id: str | None,
          reason: str, action: str = "applied") -> ApplyResult:
    """Write ``targets`` (axis → gains or schedule) as one unit; restore everything (a schedule
    the axis ran included) on any failure."""
    before = {a: read_settings(driver, a) for a in targets}
    ids = [audit.append("applying", axis=a, rec_id=rec_id, before=as_dict(before[a]),
                        after=as_dict(g), reason=reason).change_id for a, g in targets.items()]
    touched: list[str] = []
    try:
        for a, g in targets.items():
            touched.append(a)
            _write_checked(driver, a, g)
    except Exception as exc:  # any failure: put every touched axis back, then report
        why = f"{type(exc).__name__}: {exc}" if not isinstance(exc, DriverError) else str(exc)
        ids += restore(driver, audit, {a: before[a] for a in touched}, rec_id=rec_id,
                       reason=f"apply failed ({why}); previous gains restored")
        return ApplyResult(False, why, before, {}, ids)
    for a, g in targets.items():
        ids.append(audit.append(action, axis=a, rec_id=rec_id, before=as_dict(before[a]),
                                after=as_dict(g), reason=reason).change_id)
    return ApplyResult(True, reason, before, dict(targets), ids)


def restore(driver: Driver, audit: AuditLog, gains: dict[str, Settings], *, rec_id: str | None,
            reason: str) -> list[str]:
    """Write back saved settings axis by axis (best effort on every axis), logging each outcome."""
    ids = []
    for a, g in gains.items():
        try:
            now = read_settings(driver, a)
            _write_checked(driver, a, g)
            ids.append(audit.append("rolled_back", axis=a, rec_id=rec_id, before=as_dict(now),
                                    after=as_dict(g), reason=reason).change_id)
        except Exception as exc:  # keep going: the other axes must still be restored
            ids.append(audit.append("refused", axis=a, rec_id=rec_id, after=as_dict(g),
                                    reason=f"RESTORE FAILED: {exc}; check the drive by hand").change_id)
    return ids
