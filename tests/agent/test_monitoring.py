"""Monitoring while an axis is excited, and the driver's one owner.

With real processes (an agent daemon on the simulated mcu5x, a router in this process, our own
Zenoh subscriber): during a capture of X every other axis keeps streaming (no gap > 0.5 s), each
axis's seq is consecutive, and X's blocks say it is being excited. In process: every call to the
driver, from a capture, an apply, the monitor and the status, runs on one thread.
"""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict

import pytest

from machdr.agent import control
from machdr.agent.owner import DriverOwner, WrongThread
from machdr.shared import machine, topics
from machdr.shared.recommendation import MonitorBlock

from tests.testkit import agent_doc, cli, spawn, toml_text, wait_for

MCU = machine.load("mcu5x")


def _timeline(blocks: list[MonitorBlock]) -> list[tuple[float, float]]:
    """(start, end) of each block in seq order: its samples stand for n / rate_hz seconds."""
    return [(b.t0_s, b.t0_s + len(b.position) / b.rate_hz) for b in blocks]


@pytest.mark.slow
def test_every_other_axis_streams_during_a_capture(tmp_path, zenoh_router, zenoh_client):
    doc = agent_doc(zenoh_router, duration_s=20.0, monitor_rate_hz=100.0, policy="manual")
    (tmp_path / "agent.toml").write_text(toml_text(doc))
    got: dict[str, list[MonitorBlock]] = defaultdict(list)
    lock = threading.Lock()

    def on_block(smp):
        b = MonitorBlock.from_bytes(smp.payload.to_bytes())
        with lock:
            got[b.axis].append(b)

    s = zenoh_client()
    sub = s.declare_subscriber(topics.monitor("mcu5x", "*"), on_block)
    p = spawn(tmp_path, "agent", "machdr-agent", "run", "-c", str(tmp_path / "agent.toml"))
    try:
        wait_for(lambda: control.daemon_running(tmp_path / "state"), 30, "the agent")
        wait_for(lambda: len(got) == len(MCU.axes), 20, "monitoring of every axis")
        time.sleep(0.5)
        t0 = time.time()
        r = cli("machdr-agent", "capture", "-c", str(tmp_path / "agent.toml"), "--axis", "X",
                "--json", "--no-publish", timeout=180)
        t1 = time.time()
        assert json.loads(r.stdout)["aborted"] is False
        time.sleep(0.5)
    finally:
        sub.undeclare()
        p.terminate()
        assert p.wait(30) == 0
    assert t1 - t0 > 1.0, "the capture was too short to show a pause"
    with lock:
        blocks = {ax: sorted(bs, key=lambda b: b.seq) for ax, bs in got.items()}
    excited = [b for b in blocks["X"] if b.activity == "capture"]
    assert any(b.state == "exciting" for b in excited), "X's blocks never said it was excited"
    assert blocks["X"][-1].state == "idle" and blocks["X"][-1].activity == ""
    c0, c1 = excited[0].t0_s, _timeline(excited)[-1][1]       # the capture, seen from X
    assert t0 < c0 < c1 < t1 + 0.2   # a block that ends the capture may run past it
    for ax, bs in blocks.items():
        seqs = [b.seq for b in bs]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"{ax}: seq jumps {seqs}"
        if ax == "X":
            continue
        span = [(a, b) for a, b in _timeline(bs) if b > c0 - 1 and a < c1 + 1]
        gaps = [(a1 - b0, round(b0 - c0, 2)) for (_, b0), (a1, _) in zip(span, span[1:])]
        assert max(gaps)[0] < 0.5, f"{ax}: monitoring gap (s, at) {max(gaps)} during the capture of X"
        covered = sum(min(b, c1) - max(a, c0) for a, b in span if b > c0 and a < c1)
        assert covered > 0.8 * (c1 - c0), \
            f"{ax}: {covered:.2f} s of {c1 - c0:.2f} s covered {[g for g in gaps if g[0] > 0.02]}"
        inside = [b for b in bs if c0 < b.t0_s < c1]
        assert inside and all(b.state != "exciting" and b.activity == "" for b in inside)


class _Spy:
    """A simulated TNC640 that records the thread of every call."""

    def __init__(self, raw):
        self.raw, self.threads = raw, set()
        self.machine, self.name = raw.machine, raw.name

    def __getattr__(self, name):
        attr = getattr(self.raw, name)
        if not callable(attr):
            return attr

        def call(*a, **kw):
            self.threads.add(threading.current_thread().name)
            return attr(*a, **kw)
        return call


def test_one_thread_owns_the_driver(tmp_path):
    """A capture, an apply, the status and 0.5 s of monitoring: one thread calls the driver;
    a call from any other thread is refused."""
    import asyncio

    from machdr.agent import apply as ap
    from machdr.agent import capture as cap
    from machdr.agent.config import AgentConfig
    from machdr.shared.gains import Gains
    from machdr.simulator.tnc640 import SimulatedTNC640
    spy = _Spy(SimulatedTNC640(MCU, realism=False))
    owner = DriverOwner(MCU.axes, lambda: spy, refresh_s=0.005)
    cfg = AgentConfig.model_validate({"excitation": {"velocity": {"duration_s": 1.0},
                                                     "position": {"duration_s": 1.0}}})

    def capture(d):
        plan = cap.plan_capture(MCU, "Y", ["velocity", "position"], cfg, d.read_gains("Y"),
                                d.read_state("Y").position, machine_id="mcu5x")
        return cap.run(d, plan, tmp_path)

    async def main():
        await owner.start()
        stop = threading.Event()

        def monitor():   # what the monitor thread does: poll and read the snapshot
            while not stop.is_set():
                owner.poll()
                owner.snapshot()
                time.sleep(0.002)
        th = threading.Thread(target=monitor, name="monitor")
        th.start()
        try:
            res = await owner.exclusive("capture", "Y", capture, owner.driver)
            g = MCU.axes["X"].gains
            new = {"X": Gains(kpp=g.kpp * 1.05, kvp=g.kvp, kvi=g.kvi)}
            from machdr.agent.audit import AuditLog
            audit = AuditLog(tmp_path / "audit.db", "mcu5x")
            out = await owner.exclusive("apply", ["X"], ap.apply, owner.driver, audit, new,
                                        rec_id="r1", reason="test")
            audit.close()
            gains = await owner.call(owner.gains)
            await asyncio.sleep(0.3)
        finally:
            stop.set()
            th.join()
        snap = owner.snapshot()
        with pytest.raises(WrongThread):
            owner.driver.read_gains("X")
        await owner.close()
        return res, out, gains, snap

    res, out, gains, snap = asyncio.run(main())
    assert not res.aborted and out.applied
    assert gains["X"].kpp == pytest.approx(MCU.axes["X"].gains.kpp * 1.05)
    assert snap["X"].state.gains == gains["X"]          # the status reads the new gains
    assert set(snap) == set(MCU.axes) and all(s.activity == "" for s in snap.values())
    assert len(spy.threads) == 1 and next(iter(spy.threads)).startswith("driver"), spy.threads
