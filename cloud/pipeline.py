"""The cloud's work between ingest and recommendation: identify fresh axes, tune complete groups.

Runs in the daemon's worker pool (never on a Zenoh callback thread). Every step reads its inputs
from the history and writes its result there first, so a crash repeats at most the step it
interrupted (``jobs`` table), and a step whose inputs have not changed is skipped.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Callable, Mapping
from pathlib import Path

from machdr.shared import capturefile
from machdr.shared import gains as gainset
from machdr.shared import machine as machines
from machdr.shared.errors import MachdrError
from machdr.shared.gains import Gains
from machdr.shared.machine import Machine
from machdr.shared.messages import CapturePlan
from machdr.shared.recommendation import Recommendation

from . import design, engine, spread
from .config import CloudConfig
from .identification import Identification
from .store import Store

log = logging.getLogger("machdr.cloud.pipeline")


class Pipeline:
    """Identification and tuning over the history; pure functions of what is stored."""

    def __init__(self, cfg: CloudConfig, store: Store, data_dir: Path):
        self.cfg, self.store, self.data_dir = cfg, store, Path(data_dir)
        self._machines: dict[str, Machine] = {}
        # store-then-publish in seq order: one worker allocates seq 3 and another seq 4, and 4
        # must not reach the agent first (it would then drop 3 as a replay)
        self._publish_order = threading.Lock()

    def machine(self, machine_id: str) -> Machine | None:
        """The machine description for an id (cached); None if the cloud does not know it."""
        if machine_id not in self._machines:
            spec = self.cfg.machine_spec(machine_id)
            if spec is None:
                return None
            m = machines.load(spec)
            if m.id != machine_id:
                raise MachdrError(f"machine file {spec} has id {m.id!r}, expected {machine_id!r}")
            self._machines[machine_id] = m
        return self._machines[machine_id]

    # --- identification -------------------------------------------------------------------
    def fresh_inputs(self, machine_id: str, axis: str) -> list[dict] | None:
        """The newest complete capture of each loop, if both loops exist and are not yet modelled."""
        last: dict[str, dict] = {}
        for c in self.store.captures(machine_id, axis):
            if not c["aborted"]:
                for loop in c["loops"]:
                    last[loop] = c
        if not {"velocity", "position"} <= set(last):
            return None
        chosen = sorted({c["capture_id"]: c for c in last.values()}.values(),
                        key=lambda c: c["received_at"])
        prev = self.store.latest_models(machine_id).get(axis)
        if prev and set(prev["capture_ids"]) == {c["capture_id"] for c in chosen}:
            return None
        return chosen

    def identify(self, machine_id: str, axis: str,
                 decoded: Mapping[str, capturefile.Capture] | None = None,
                 job: tuple[str, str] | None = None, done: bool = False) -> dict | None:
        """Identify ``axis`` from its freshest captures and store the model; None if nothing new.

        ``decoded``: captures at hand by id (as ingest decoded them); the other inputs are read
        from their files, each once. ``job`` (job id, claimer): the model is stored only while
        that claim holds, with ``done`` together with the job's done mark.
        """
        m = self.machine(machine_id)
        inputs = self.fresh_inputs(machine_id, axis) if m else None
        if not inputs:
            return None
        decoded = decoded or {}
        caps = [decoded.get(c["capture_id"]) or capturefile.read(self.data_dir / c["path"])
                for c in inputs]
        masses = self._masses(machine_id)
        refused: list = []
        models = engine.identify_captures(m, caps, known_mt=masses, refused=refused)
        if refused:
            a, exc = refused[0]
            log.warning("%s/%s: identification refused: %s", machine_id, a, exc)
            return {"refused": str(exc)}
        doc = models[0].as_dict()
        prev = self.store.latest_models(machine_id).get(axis)
        drift = self.drift(prev["model"] if prev else None, doc)
        mid = self.store.add_model(machine_id, axis, [c["capture_id"] for c in inputs], doc, drift,
                                   job=job, done=done)
        if drift.get("flag"):
            log.warning("%s/%s: drift: %s", machine_id, axis, drift["message"])
        return {"model_id": mid, "model": doc, "drift": drift}

    def drift(self, old: dict | None, new: dict) -> dict:
        """Relative change of the identifiable groups since the last model (paper: 'stiffness
        has changed'); flagged beyond ``tuning.drift_threshold`` and beyond 3σ of the two
        estimates together (a noisy Bm moving 8 % at ±12 % is not drift)."""
        if not old:
            return {}
        changes, sigma = {}, {}
        pairs = [(k, old["params"].get(k), new["params"].get(k),
                  (old.get("stderr") or {}).get(k), (new.get("stderr") or {}).get(k))
                 for k in ("jm", "bm")]
        og, ng = old.get("groups") or {}, new.get("groups") or {}
        pairs += [(k, og.get(k), ng.get(k), og.get(f"{k}_stderr"), ng.get(f"{k}_stderr"))
                  for k in ("k_mt", "ct_mt")]   # the identifiable table groups K/Mt, Ct/Mt
        for key, a, b, sa, sb in pairs:
            sa, sb = sa or 0.0, sb or 0.0
            if not (a and b) or a <= 3 * sa or b <= 3 * sb:   # zero within its uncertainty
                continue
            changes[key] = b / a - 1
            sigma[key] = (b / a) * math.hypot(sa / a, sb / b)
        if not changes:
            return {}
        real = {k: v for k, v in changes.items() if abs(v) > 3 * sigma[k]}
        worst = max(real or changes, key=lambda k: abs(changes[k]))
        flag = bool(real) and abs(changes[worst]) > self.cfg.tuning.drift_threshold
        word = "down" if changes[worst] < 0 else "up"
        return {"flag": flag, "changes": changes, "sigma": sigma,
                "message": f"{worst} {word} {abs(changes[worst]) * 100:.1f} % "
                           f"(±{sigma[worst] * 100:.1f} %, 1σ) since the last model"}

    # --- tuning ---------------------------------------------------------------------------
    def group_of(self, machine: Machine, axis: str) -> list[str]:
        return next(g for g in machine.groups() if axis in g)

    def tune(self, machine_id: str, axis: str,
             publish: Callable[[Recommendation], None] | None = None,
             job: tuple[str, str] | None = None,
             decoded: Mapping[str, capturefile.Capture] | None = None) -> Recommendation | None:
        """Tune the sync group of ``axis`` if every member has a model newer than the last
        recommendation; store and return the recommendation (None if nothing to do).

        A member modelled from a capture of a capture plan that is not the plan's last waits
        for it (None); then every axis whose plan repeated its newest capture carries the
        run-to-run spread of those repeats (:meth:`spreads`). ``decoded``: captures at hand.

        The recommendation's seq is allocated by the store as it is written (the message is
        built with that seq, so what is published is what is stored); ``publish`` is then
        called with it, in seq order, unless every gain moves by less than ``[tuning]
        min_change``: such a near no-op is stored with status ``no_change`` and not published
        (the agent would apply, verify and audit a change of nothing). ``job`` (job id,
        claimer): the recommendation and the job's done mark commit in one transaction, only
        while that claim holds; the store-then-publish order holds across processes too
        (``Store.publish_lock``).
        """
        m = self.machine(machine_id)
        if m is None:
            return None
        group = self.group_of(m, axis)
        latest = self.store.latest_models(machine_id)
        if any(a not in latest for a in group):
            return None
        ids = sorted(latest[a]["model_id"] for a in group)
        if self.store.tuned_from(machine_id, group) == ids:
            return None   # nothing new since the last recommendation of this group
        newest = {a: self._newest_full(latest[a]) for a in group}
        open_plans = [f"{a}: plan {p.plan_id} at {p.position_index + 1}/{p.positions}, repeat "
                      f"{p.repeat + 1}/{p.repeats}" for a in group
                      if (p := _plan_of(newest[a])) is not None and not _last_slot(p)
                      and not self._cut_off(machine_id, newest[a], p)]
        if open_plans:   # tuned once the plan's last capture is in (docs/daemons.md)
            log.info("%s: waiting for the capture plan's last capture (%s)", machine_id,
                     "; ".join(open_plans))
            return None
        sub = _subset(m, group)
        changes = self.store.changes(machine_id)
        models = [self._model_now(latest[a]["model"], [c for c in changes if c["axis"] == a])
                  for a in group]
        kw = dict(method=self.cfg.tuning.method, max_step_ratio=self.cfg.tuning.max_step_ratio,
                  structure=self.cfg.tuning.structure)
        caps, done = self.plan_captures(machine_id, sub, newest, decoded)
        kw["measured"] = self.measured(machine_id, sub, caps, done)
        found = engine.tune_machine(sub, models=models, verify=True, circle=True, **kw)
        found = spread.with_spread(found, self.spreads(machine_id, sub, caps, done, models, **kw))
        reason = "; ".join(f"{a}: {latest[a]['drift']['message']}" for a in group
                           if latest[a]["drift"].get("flag")) or "new identification"
        rec = self.recommendation(found, reason)
        moved = largest_change(rec)
        status = "published" if moved >= self.cfg.tuning.min_change else "no_change"
        with self._publish_order, self.store.publish_lock(machine_id):
            seq = self.store.add_recommendation(rec.rec_id, machine_id, found.bw_hz(),
                                                rec.model_dump(mode="json"), status, group=group,
                                                model_ids=ids, design=found.model_dump(mode="json"),
                                                job=job)
            if seq is None:   # a concurrent tune of this group from the same models stored first
                return None
            rec = rec.model_copy(update={"seq": seq})
            if status == "no_change":
                log.info("%s: recommendation %s (seq %d) moves no gain by [tuning] min_change = "
                         "%g or more (at most %.2g %%): recorded as no_change, not published",
                         machine_id, rec.rec_id, seq, self.cfg.tuning.min_change, moved * 100)
            elif publish is not None:
                publish(rec)
        return rec

    def _cut_off(self, machine_id: str, newest: dict, plan: CapturePlan) -> bool:
        """Whether ``newest``'s capture plan was cut off: a capture of it (this axis) that came
        in after ``newest`` was aborted, so its last capture will not come (logged once, here)."""
        rows = self.store.captures(machine_id, newest["axis"], plan_id=plan.plan_id)
        cut = next((r for r in rows if r["aborted"] and r["received_at"] >= newest["received_at"]
                    and r["capture_id"] != newest["capture_id"]), None)
        if cut is not None:
            log.warning("%s/%s: capture plan %s was cut off (capture %s aborted): tuning from the "
                        "captures it completed", machine_id, newest["axis"], plan.plan_id, cut["capture_id"])
        return cut is not None

    # --- run-to-run spread over a capture plan's repeats -------------------------------------
    def _newest_full(self, model_row: dict) -> dict | None:
        """The newest capture of both loops a model was identified from (its stored row)."""
        rows = [self.store.has_capture(cid) for cid in model_row["capture_ids"]]
        full = [r for r in rows if r and not r["aborted"]
                and {"velocity", "position"} <= set(r["loops"])]
        return max(full, key=lambda r: r["received_at"]) if full else None

    def repeats(self, machine_id: str, newest: dict | None) -> list[dict]:
        """The stored captures of ``newest``'s capture plan and axis (complete, received no
        later than it), oldest first, ``newest`` last; [] outside a plan. Which of them repeat
        it (the same loops, position and payload) is :func:`spread.repeat_sets`' rule."""
        if _plan_of(newest) is None:
            return []
        rows = [r for r in self.store.captures(machine_id, newest["axis"], plan_id=newest["plan_id"])
                if not r["aborted"] and r["capture_id"] != newest["capture_id"]
                and r["received_at"] <= newest["received_at"]]
        return rows + [newest]

    def plan_captures(self, machine_id: str, sub: Machine, newest: Mapping[str, dict | None],
                      decoded: Mapping[str, capturefile.Capture] | None = None
                      ) -> tuple[list[capturefile.Capture], dict[str, Identification]]:
        """(captures, {capture id: its stored identification}) of the capture plans of the
        newest captures of ``sub``'s axes (:meth:`repeats`), oldest first; ([], {}) outside plans.
        Each capture's own identification was stored as it came in and is not made again."""
        rows = [r for a in sub.axes for r in self.repeats(machine_id, newest.get(a))]
        if len(rows) < 2:
            return [], {}
        decoded = decoded or {}
        caps = [decoded.get(r["capture_id"]) or capturefile.read(self.data_dir / r["path"])
                for r in rows]
        ids = {r["capture_id"] for r in rows}
        done = {m["capture_ids"][0]: Identification.parse(m["model"], "history")
                for a in sub.axes for m in self.store.models(machine_id, a)
                if len(m["capture_ids"]) == 1 and m["capture_ids"][0] in ids}
        return caps, done

    def _masses(self, machine_id: str) -> dict[str, float]:
        return self.cfg.machines[machine_id].mass_kg if machine_id in self.cfg.machines else {}

    def measured(self, machine_id: str, sub: Machine, caps: list[capturefile.Capture],
                 done: dict[str, Identification]) -> dict[str, list[Identification]] | None:
        """{axis: its plants measured by the plan at other positions or payloads}
        (:func:`engine.identify_positions`), cases the design must hold on; None outside plans.
        A capture the identification refuses is left out (logged): the design then holds on
        the places that were measured."""
        if not caps:
            return None
        refused: list = []
        try:
            out = engine.identify_positions(sub, caps, self._masses(machine_id), identified=done,
                                            refused=refused)
        except MachdrError as exc:
            log.warning("%s: the plan's other positions are not cases: %s", machine_id, exc)
            return None
        for cid, exc in refused:
            log.warning("%s: capture %s is not a case of the design (identification refused: %s)",
                        machine_id, cid, exc)
        return out

    def spreads(self, machine_id: str, sub: Machine, caps: list[capturefile.Capture],
                done: dict[str, Identification], models: list[Identification], **tune_kw) -> dict:
        """{axis: Spread} of each axis of ``sub`` whose newest capture a capture plan repeated
        at its position (``caps``, ``done``: :meth:`plan_captures`): each repeat identified and
        designed as the recommendation was (:func:`spread.repeat_spreads`, the CLI's rule); {}
        where none did. A repeat the identification refuses leaves the recommendation without
        a spread (logged)."""
        if len(caps) < 2:
            return {}
        try:
            return spread.repeat_spreads(sub, caps, models, known_mt=self._masses(machine_id),
                                         identified=done, **tune_kw)
        except MachdrError as exc:
            log.warning("%s: no run-to-run spread: %s", machine_id, exc)
            return {}

    def recommendation(self, found: design.MachineDesign, reason: str) -> Recommendation:
        """The wire message of a design; its seq is 0 until the store allocates it."""
        return design.recommendation(found, seq=0, reason=reason)

    @staticmethod
    def _model_now(doc: dict, changes: list[dict]) -> Identification:
        """A stored identification with the gains the axis runs now (see :func:`current_gains`)."""
        ident = Identification.parse(doc, "history")
        now = current_gains(ident.gains.as_dict(), changes)
        return ident.model_copy(update={"gains": Gains(**now)}) if now else ident


def largest_change(rec: Recommendation) -> float:
    """The largest relative move of any gain of any axis, |after - before| / |before|."""
    worst = 0.0
    for a in rec.axes:
        for k in gainset.GAIN_NAMES:
            b, n = float(getattr(a.before, k)), float(getattr(a.after, k))
            worst = max(worst, abs(n - b) / abs(b) if b else (0.0 if n == b else math.inf))
    return worst


def current_gains(captured: dict | None, changes: list[dict]) -> dict | None:
    """The axis's gains now: from those its model was captured at, followed through the agent's
    reported changes in order (applied: before -> after; rolled back: -> the restored set).

    Clock-free: a change counts when its "before" is the set we have got to, so a model captured
    before two applies ends at the second one's "after", and one captured after them stays put.
    """
    now = dict(captured) if isinstance(captured, dict) else None
    for c in changes:
        b, a = c.get("before"), c.get("after")
        if c.get("action") in ("applied", "rolled_back") and isinstance(a, dict) and \
                isinstance(b, dict) and gainset.same(b, now):
            now = {k: (float(a[k]) if k != "filters" else a[k]) for k in (*gainset.SETTING_NAMES,
                   "filters") if k in a}
    return now


def _plan_of(row: dict | None) -> CapturePlan | None:
    """A stored capture's place in its capture plan (None: a single capture)."""
    doc = (row or {}).get("meta", {}).get("capture_plan") if row else None
    return CapturePlan.model_validate(doc) if doc else None


def _last_slot(p: CapturePlan) -> bool:
    """The plan's last capture: its last position's last repeat."""
    return p.position_index == p.positions - 1 and p.repeat == p.repeats - 1


def _subset(m: Machine, axes: list[str]) -> Machine:
    """The machine with only ``axes`` (one sync group), so tuning sees just that group."""
    groups = [g for g in m.machine.sync_groups if set(g) <= set(axes)]
    info = m.machine.model_copy(update={"sync_groups": groups})
    return m.model_copy(update={"machine": info, "axes": {a: m.axes[a] for a in axes}})
