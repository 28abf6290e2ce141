"""Settings scheduled along a LinuxCNC axis's travel: the ``machdr_sched`` HAL component between
the position feedback and the pids' gain pins, and the HAL values of a GainSchedule
(docs/linuxcnc.md, "Scheduled settings").

Per linear axis ``<a>`` (name configurable, ``[linuxcnc.axes.<A>] sched``)::

    position feedback ─▶ sched-<a> ─▶ pid-<a>-pos.Pgain, .FF1, pid-<a>-vel.Pgain, .Igain

With the schedule off the component passes the one set the driver writes (its ``set-*``
parameters); on, it interpolates each gain linearly in the feedback between the support points
around it, the end point's value beyond the ends (``GainSchedule.at``), every servo period.
"""

from __future__ import annotations

from machdr.shared.errors import DriverError
from machdr.shared.gains import Gains
from machdr.shared.schedule import MAX_POINTS, GainSchedule, SchedulePoint

SCHED_BUILD = 1      # machdr_sched's ``build`` parameter: the driver refuses another version
# (out pin of the component, pid pin it drives, set-* parameter of the one set), in this order
GAINS = (("pos-pgain", "pos", "Pgain"), ("pos-ff1", "pos", "FF1"),
         ("vel-pgain", "vel", "Pgain"), ("vel-igain", "vel", "Igain"))

SCHED_COMP = r'''component machdr_sched "Machine Dr.: one axis's pid gains scheduled along its travel";
description """Between the measured position and an axis's pid gain pins (Machine Dr., docs/linuxcnc.md).
Every servo period, before the pids: with the schedule off the out pins are the set-* parameters
(the one set of settings the driver writes); on, each out pin is interpolated linearly in the
feedback between the two support points around it, the end point's value beyond the ends. A table
(pt-*, count, enable) is staged: it is taken as a whole, in one period, when load is set (the
component then clears load), so a half-written table never runs.""";
pin in float feedback "measured position, m";
pin out float pos_pgain "to the position pid's Pgain";
pin out float pos_ff1 "to the position pid's FF1";
pin out float vel_pgain "to the velocity pid's Pgain";
pin out float vel_igain "to the velocity pid's Igain";
pin out bit running "the schedule runs (the table taken at the last load)";
pin out u32 points "support points running (0: the set-* parameters run)";
param rw float set_pos_pgain = 1 "Pgain of the position pid without a schedule";
param rw float set_pos_ff1 = 0 "FF1 of the position pid without a schedule";
param rw float set_vel_pgain = 1 "Pgain of the velocity pid without a schedule";
param rw float set_vel_igain = 0 "Igain of the velocity pid without a schedule";
param rw bit enable "staged: true runs the table";
param rw u32 count "staged: support points in the table, 2..16";
param rw float pt_x_#[16] "staged: position of support point i, m (increasing)";
param rw float pt_pos_pgain_#[16] "staged: position pid's Pgain at point i";
param rw float pt_pos_ff1_#[16] "staged: position pid's FF1 at point i";
param rw float pt_vel_pgain_#[16] "staged: velocity pid's Pgain at point i";
param rw float pt_vel_igain_#[16] "staged: velocity pid's Igain at point i";
param rw bit load "set after staging a table: taken, and cleared, at the next period";
param r u32 build = 1 "version of this component";
variable double lx[16];
variable double lg[64];
variable int live_n = 0;
function _ "interpolate the gains at the measured position";
license "GPL";
;;
FUNCTION(_) {
    int i, j, ok;
    double x, t, *a, *b;
    if (load) {
        live_n = count > 16 ? 16 : (int)count;
        ok = enable && live_n >= 2;
        for (i = 0; i < live_n; i++) {
            lx[i] = pt_x(i);
            lg[4 * i] = pt_pos_pgain(i);
            lg[4 * i + 1] = pt_pos_ff1(i);
            lg[4 * i + 2] = pt_vel_pgain(i);
            lg[4 * i + 3] = pt_vel_igain(i);
            if (i > 0 && !(lx[i] > lx[i - 1])) ok = 0;
        }
        running = ok;
        points = ok ? live_n : 0;
        load = 0;
    }
    if (!running) {
        pos_pgain = set_pos_pgain;
        pos_ff1 = set_pos_ff1;
        vel_pgain = set_vel_pgain;
        vel_igain = set_vel_igain;
        return;
    }
    x = feedback;
    if (x <= lx[0] || x >= lx[live_n - 1]) {
        a = x <= lx[0] ? lg : lg + 4 * (live_n - 1);
        pos_pgain = a[0]; pos_ff1 = a[1]; vel_pgain = a[2]; vel_igain = a[3];
        return;
    }
    for (i = 0; i < live_n - 2 && x >= lx[i + 1]; i++) ;
    a = lg + 4 * i;
    b = a + 4;
    t = x - lx[i];
    j = 0;   /* as numpy.interp: slope times the distance from the point below */
    pos_pgain = (b[j] - a[j]) / (lx[i + 1] - lx[i]) * t + a[j]; j++;
    pos_ff1 = (b[j] - a[j]) / (lx[i + 1] - lx[i]) * t + a[j]; j++;
    vel_pgain = (b[j] - a[j]) / (lx[i + 1] - lx[i]) * t + a[j]; j++;
    vel_igain = (b[j] - a[j]) / (lx[i + 1] - lx[i]) * t + a[j];
}
'''


def wiring(show_pin: list[str]) -> dict[str, str | None]:
    """pin name → the signal it is linked to (None: unlinked), from ``halcmd -s show pin`` lines
    (``owner type dir value name [<== | ==> | <=> signal]``)."""
    out: dict[str, str | None] = {}
    for ln in show_pin:
        f = ln.split()
        if len(f) >= 5 and f[1] in ("bit", "float", "s32", "u32", "s64", "u64", "port"):
            out[f[4]] = f[6] if len(f) >= 7 and f[5] in ("<==", "==>", "<=>") else None
    return out


def wired_pins(sched: str, pos_pid: str, vel_pid: str | None) -> list[tuple[str, str]]:
    """(component pin, pid pin) pairs that must share a signal: the feedback, and each gain."""
    pairs = [(f"{sched}.feedback", f"{pos_pid}.feedback")]
    for out, loop, pin in GAINS:
        pid = pos_pid if loop == "pos" else vel_pid
        if pid is not None:
            pairs.append((f"{sched}.{out}", f"{pid}.{pin}"))
    return pairs


def check_wiring(axis: str, sched: str, links: dict[str, str | None],
                 pairs: list[tuple[str, str]]) -> bool:
    """True: ``sched`` drives the axis's pid gains (schedules possible); False: it is loaded but
    drives none of them (one set, written to the pids as without it). DriverError on a half
    wiring, where neither way of writing would reach every pin."""
    same = [links.get(a) is not None and links.get(a) == links.get(b) for a, b in pairs]
    gains = same[1:]
    if all(same):
        return True
    if not any(gains):
        return False
    missing = [b for (a, b), ok in zip(pairs, same) if not ok]
    raise DriverError(f"axis {axis}: {sched} drives some pid gains but not {', '.join(missing)}",
                      hint=f"net every pin of {sched} as in docs/linuxcnc.md (Scheduled settings), "
                      f"or unload {sched}")


def one_set(sched: str, values: dict[str, float], pos_pid: str, vel_pid: str | None) -> dict[str, float]:
    """``values`` (hal_settings' pid pins → value) with the pid gains moved to the component's
    set-* parameters, the schedule switched off, and the load last."""
    targets = {f"{pos_pid if loop == 'pos' else vel_pid}.{pin}": f"{sched}.set-{out}"
               for out, loop, pin in GAINS if (pos_pid if loop == "pos" else vel_pid)}
    out = {targets.get(k, k): v for k, v in values.items()}
    out.update({f"{sched}.enable": 0, f"{sched}.load": 1})
    return out


def table(sched: str, schedule: GainSchedule, r_m_rad: float, vel_pid: bool) -> dict[str, float]:
    """The staged table of ``schedule`` (positions in m, pid values as hal_settings: Pgain =
    Kpp/R, FF1 = vel_ff/R, Kvp, Kvi), the enable, and the load last."""
    if len(schedule.points) > MAX_POINTS:
        raise DriverError(f"{len(schedule.points)} support points, {sched} holds {MAX_POINTS}")
    out: dict[str, float] = {}
    for i, p in enumerate(schedule.points):
        g = p.gains
        out[f"{sched}.pt-x-{i}"] = p.position_mm * 1e-3
        out[f"{sched}.pt-pos-pgain-{i}"] = g.kpp / r_m_rad
        out[f"{sched}.pt-pos-ff1-{i}"] = g.vel_ff / r_m_rad
        if vel_pid:
            out[f"{sched}.pt-vel-pgain-{i}"] = g.kvp
            out[f"{sched}.pt-vel-igain-{i}"] = g.kvi
    out.update({f"{sched}.count": len(schedule.points), f"{sched}.enable": 1, f"{sched}.load": 1})
    return out


def table_names(sched: str, count: int) -> list[str]:
    return [f"{sched}.{q}-{i}" for i in range(count)
            for q in ("pt-x", "pt-pos-pgain", "pt-pos-ff1", "pt-vel-pgain", "pt-vel-igain")]


def schedule_of(sched: str, v: dict[str, float], count: int, r_m_rad: float, common: Gains,
                drive: tuple[float, float] | None) -> GainSchedule:
    """The GainSchedule of a staged table's values (halcmd's 7 digits; kpp and vel_ff rounded to
    7 digits after multiplying by R, as the one set); ``common``: the filters and ff_time_s
    every point shares (the ones HAL runs), ``drive``: Kvp and Kvi of a velocity-mode drive."""
    d7 = lambda x: float(f"{x:.7g}")   # noqa: E731
    pts = []
    for i in range(count):
        kvp, kvi = drive if drive is not None else (v[f"{sched}.pt-vel-pgain-{i}"],
                                                    v[f"{sched}.pt-vel-igain-{i}"])
        g = common.update(kpp=d7(v[f"{sched}.pt-pos-pgain-{i}"] * r_m_rad), kvp=kvp, kvi=kvi,
                          vel_ff=min(d7(v[f"{sched}.pt-pos-ff1-{i}"] * r_m_rad), 1.0))
        pts.append(SchedulePoint(position_mm=d7(v[f"{sched}.pt-x-{i}"] * 1e3), gains=g))
    return GainSchedule(points=pts)
