"""A real history of mcu5x for the report tests: simulator captures → Store → Pipeline → apply.

Every axis is captured (both loops, short sweeps) on the simulated TNC640 through
``agent.capture``, stored under a data dir the way the cloud's ingest stores them, identified
and tuned by the cloud's ``Pipeline``, applied on the simulator with the agent's ``apply`` (its
audit entries become the history's changes), and re-captured at the new gains (position loop)
so the report has a measured "after" FRF.

Linear axes run with the simulator's realism (noise, quantisation, friction); rotary axes without
it, because the agent's auto amplitude on them is below the speed quantisation and identification
refuses them (docs/identification.md §5; an agent setting, issue 3).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from machdr.agent import apply as agent_apply
from machdr.agent.audit import AuditLog
from machdr.agent.capture import plan_capture, run
from machdr.agent.config import AgentConfig
from machdr.cloud.config import default
from machdr.cloud.pipeline import Pipeline
from machdr.cloud.store import Store
from machdr.shared import machine as machines
from machdr.shared.gains import Gains
from machdr.simulator.tnc640 import SimulatedTNC640

MACHINE = "mcu5x"


def _store_capture(store: Store, data_dir: Path, res) -> None:
    rel = Path("captures") / res.meta.machine_id / res.meta.axis / res.path.name
    dst = data_dir / rel
    dst.parent.mkdir(parents=True, exist_ok=True)
    blob = res.path.read_bytes()
    dst.write_bytes(blob)
    store.add_capture(res.capture_id, res.meta.machine_id, res.meta.axis, list(res.meta.loops),
                      hashlib.sha256(blob).hexdigest(), str(rel), len(blob), res.aborted,
                      res.meta.model_dump(mode="json"))


def _capture(sim, m, axis: str, loops: list[str], out: Path, duration_s: float):
    plan = plan_capture(m, axis, loops, AgentConfig(), sim.read_gains(axis),
                        sim.read_state(axis).position, duration_s=duration_s)
    plan.check()
    res = run(sim, plan, out)
    assert not res.aborted, res.reason
    return res


class _ByAxis:
    """One driver over two simulators, chosen per axis (what ``apply`` and ``run`` need)."""

    def __init__(self, sims: dict):
        self.sims = sims

    def __getattr__(self, name):
        return getattr(next(iter(self.sims.values())), name)

    def read_gains(self, axis):
        return self.sims[axis.upper()].read_gains(axis)

    def write_gains(self, axis, gains):
        return self.sims[axis.upper()].write_gains(axis, gains)


def build(root: Path, duration_s: float = 2.5,
          verify_axes: tuple[str, ...] = ("X", "C")) -> dict:
    """Fill ``root``/data with a tuned history; returns {store, data_dir, machine, rec}."""
    m = machines.load(MACHINE)
    axes = list(m.axes)          # the sync group is all five: tuning needs every one modelled
    data_dir, spool = root / "data", root / "spool"
    data_dir.mkdir(parents=True, exist_ok=True)
    spool.mkdir(parents=True, exist_ok=True)
    store = Store(data_dir / "history.db")
    store.seen(MACHINE, name=m.machine.name)
    pipe = Pipeline(default(), store, data_dir)
    with SimulatedTNC640(m, realism=True, seed=5) as noisy, \
            SimulatedTNC640(m, realism=False) as clean:
        sims = {a: noisy if ax.kind == "linear" else clean for a, ax in m.axes.items()}
        sim = _ByAxis(sims)
        for axis in axes:
            _store_capture(store, data_dir, _capture(sims[axis], m, axis, ["velocity", "position"],
                                                     spool, duration_s))
        for axis in axes:
            got = pipe.identify(MACHINE, axis)
            assert got and "refused" not in got, got
        rec = pipe.tune(MACHINE, axes[0])
        assert rec is not None
        audit = AuditLog(root / "audit.db", MACHINE)
        targets = {a.axis: Gains(**a.after.model_dump()) for a in rec.axes}
        result = agent_apply.apply(sim, audit, targets, rec_id=rec.rec_id,
                                   reason="auto policy: within bounds and margins")
        assert result.applied, result.reason
        for e in audit.entries():
            store.add_change(e.as_dict())
        audit.close()
        for axis in verify_axes:   # verification capture at the applied gains
            _store_capture(store, data_dir, _capture(sims[axis], m, axis, ["position"], spool,
                                                     duration_s))
    return {"store": store, "data_dir": data_dir, "machine": m, "rec": rec}
