"""Run-to-run spread (issue 18): repeated capture sets of one axis at one position, each
identified alone and designed as the recommendation was, and the spread of every identified
parameter and recommended setting over them, with the sets' coherence.

    spreads = repeat_spreads(machine, captures, design, structure="full")   # {axis: Spread}
    design = with_spread(design, spreads)

A capture set is one capture file (both loops, as ``machdr-agent capture`` records them). Sets
repeat one another when they are of the same axis, at the same position (within
:data:`machdr.shared.capturefile.SAME_POSITION`) and with the same payload as the newest
capture of that axis (the one the nominal model is identified from). The statistics
(:func:`quantity`, :func:`spread_of`) are pure; the rest calls the engine on decoded captures
(docs/identification.md, "Run-to-run spread").
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping, Sequence

import numpy as np

from machdr.shared import capturefile
from machdr.shared.gains import FF_NAMES, GAIN_NAMES, Gains
from machdr.shared.machine import Machine
from machdr.shared.recommendation import SPREAD_TARGETS, QuantitySpread, Spread

from .design import MachineDesign
from .identification import Identification

PARAMS = ("je", "be", "mt", "ct", "k", "mode_hz", "damping")
WORDS = {"je": "Je", "be": "Be", "mt": "Mt", "ct": "Ct", "k": "K", "mode_hz": "table mode",
         "damping": "table damping ratio", "kpp": "Kpp", "kvp": "Kvp", "kvi": "Kvi"}


def quantity(values: Iterable[float | None], target: float | None = None) -> QuantitySpread | None:
    """Mean, sample std (ddof 1), relative std and relative range of the finite values; None
    with fewer than two. ``exceeded``: the relative range is above ``target``."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], float)
    if v.size < 2:
        return None
    mean, std = float(np.mean(v)), float(np.std(v, ddof=1))
    rel = None if mean == 0 else std / abs(mean)
    rng = None if mean == 0 else float(np.ptp(v)) / abs(mean)
    return QuantitySpread(n=int(v.size), mean=mean, std=std, rel_std=rel, rel_range=rng,
                          target=target, exceeded=bool(target is not None and rng is not None
                                                       and rng > target))


def parameters(ident: Identification) -> dict[str, float | None]:
    """The parameters whose spread is reported: Je, Be (effective on a linear axis: Jm + Mt·R²,
    Bm + Ct·R²), Mt, Ct, K, the table mode's frequency (Hz) and damping ratio."""
    p, eff = ident.params, ident.effective or {}
    return {"je": eff.get("jm", p.get("jm")), "be": eff.get("bm", p.get("bm")),
            "mt": p.get("mt"), "ct": p.get("ct"), "k": p.get("k"),
            "mode_hz": ident.resonance_hz, "damping": ident.damping_ratio}


def spread_of(axis: str, idents: Sequence[Identification], gains: Sequence[Gains], *,
              position: float | None = None, capture_ids: Sequence[str] = ()) -> Spread:
    """The spread of ``idents`` (one per capture set) and of the settings designed from each
    (``gains``, in the same order), against the issue's targets (SPREAD_TARGETS)."""
    params = {}
    for name in PARAMS:
        q = quantity([parameters(i)[name] for i in idents],
                     SPREAD_TARGETS["mode_hz"] if name == "mode_hz" else None)
        if q is not None and (q.mean != 0 or q.std != 0):
            params[name] = q
    settings = {}
    for name in GAIN_NAMES + FF_NAMES:
        vals = [float(getattr(g, name)) for g in gains]
        if not any(vals):
            continue
        q = quantity(vals, SPREAD_TARGETS["gains"] if name in GAIN_NAMES else None)
        if q is not None:
            settings[name] = q
    mins = [i.coherence_min for i in idents if i.coherence_min is not None]
    warnings = [f"{axis}: {WORDS.get(n, n)} spreads {100 * q.rel_range:.2g} % over {q.n} capture "
                f"sets (target ≤ {100 * q.target:g} %)"
                for n, q in list(params.items()) + list(settings.items()) if q.exceeded]
    return Spread(sets=len(idents), position=position, capture_ids=list(capture_ids),
                  params=params, gains=settings,
                  coherence_min=min(mins) if mins else None,
                  coherence_mean=float(np.mean([i.coherence_mean for i in idents])),
                  warnings=warnings)


# --- repeated sets in a list of captures --------------------------------------------------------

def repeat_sets(captures: Iterable[capturefile.Capture]) -> dict[str, list[capturefile.Capture]]:
    """{axis: its capture sets repeating the newest one} (complete, same loops, position and
    payload), oldest first; only axes with two sets or more."""
    by_axis: dict[str, list[capturefile.Capture]] = {}
    for c in captures:
        if not c.meta.aborted:
            by_axis.setdefault(c.meta.axis.upper(), []).append(c)
    out = {}
    for axis, caps in by_axis.items():
        last = caps[-1]
        same = [c for c in caps if set(c.recordings) == set(last.recordings)
                and capturefile.same_place(c, last)]
        if len(same) >= 2:
            out[axis] = same
    return out


def repeat_spreads(machine: Machine, captures: Iterable[capturefile.Capture],
                   models: Sequence[Identification], known_mt: dict[str, float] | None = None,
                   identified: Mapping[str, Identification] | None = None,
                   **tune_kw) -> dict[str, Spread]:
    """{axis: Spread} for every axis captured more than once at one position: each set identified
    alone (``identified``: the identifications already made of single captures, by capture id,
    which are not made again); set i of every such axis designed with the others' nominal
    ``models`` by :func:`machdr.cloud.engine.tune_machine` (``tune_kw``: as the recommendation
    was designed; no python-control check, no circle), so the gains' spread is what repeating
    the whole measurement would change in the recommendation."""
    from . import engine
    sets = repeat_sets(captures)
    if not sets:
        return {}
    known = identified or {}
    ids = {a: [known.get(c.meta.capture_id) or engine.identify_captures(machine, [c], known_mt)[0]
               for c in caps] for a, caps in sets.items()}
    nominal = {m.axis.upper(): m for m in models}
    gains: dict[str, list[Gains]] = {a: [] for a in sets}
    for i in range(max(len(v) for v in ids.values())):
        now = {**nominal, **{a: v[i] for a, v in ids.items() if i < len(v)}}
        # the model's gains are what the axis runs: each set's "before" is the nominal's
        now = {a: (m if a not in nominal else m.model_copy(update={"gains": nominal[a].gains}))
               for a, m in now.items()}
        found = engine.tune_machine(machine, [now[a] for a in machine.axes if a in now],
                                    verify=False, circle=False, **tune_kw)
        for ad in found.axes:
            if ad.axis in gains and i < len(ids[ad.axis]):
                gains[ad.axis].append(ad.after)
    return {a: spread_of(a, ids[a], gains[a], position=sets[a][-1].meta.start_position,
                         capture_ids=[c.meta.capture_id for c in sets[a]]) for a in sets}


def with_spread(design: MachineDesign, spreads: dict[str, Spread]) -> MachineDesign:
    """``design`` with each axis's spread (axes without one unchanged)."""
    if not spreads:
        return design
    axes = [a.model_copy(update={"spread": spreads[a.axis]}) if a.axis in spreads else a
            for a in design.axes]
    return design.model_copy(update={"axes": axes})
