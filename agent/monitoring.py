"""Monitoring: every axis sampled at ``monitor_rate_hz`` from the driver owner's snapshot.

The monitor never calls the driver (the owner does, on its thread); it samples the snapshot on
a fixed schedule and publishes one :class:`MonitorBlock` per axis and ``monitor_block_s``. The
samples of a block are consecutive at ``rate_hz`` from ``t0_s``. A sample the monitor could not
take fresh (the driver was not read for ``stale_s``, or this thread fell behind its schedule)
ends the block early: the next block starts later, so a pause at the source is a gap in time with
consecutive ``seq`` (per axis), and a ``seq`` jump always means a block lost on the way.
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh
import zenoh.ext as zx

from machdr.shared import topics
from machdr.shared.daemon import Daemon, undeclare
from machdr.shared.recommendation import MonitorBlock

log = logging.getLogger("machdr.agent")
JSON = zenoh.Encoding.APPLICATION_JSON
SIGNALS = ("position", "following_error", "current_a", "speed_rad_s")


class _Buffer:
    """The samples of one axis's block being built."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.t0_s: float | None = None
        self.values = {k: [] for k in SIGNALS}
        self.exciting = False
        self.activity = ""
        self.last = None   # the latest snapshot taken

    def add(self, t_s: float, snap) -> None:
        if self.t0_s is None:
            self.t0_s = t_s
        st = snap.state
        for k in SIGNALS:
            self.values[k].append(float(getattr(st, k)))
        self.exciting |= st.state == "exciting"
        self.activity = self.activity or snap.activity
        self.last = snap

    def __len__(self) -> int:
        return len(self.values["position"])


class Monitor:
    """Samples every axis on its own thread; publishes blocks per axis (see the module doc)."""

    name = "monitor"

    def __init__(self, agent):
        self.a = agent
        d = agent.cfg.daemon
        self.rate_hz = d.monitor_rate_hz
        self.period_s = 1.0 / d.monitor_rate_hz
        self.n = max(1, int(round(d.monitor_rate_hz * d.monitor_block_s)))
        self.stale_s = max(5 * self.period_s, 0.1)
        self.seq = {ax: 0 for ax in agent.machine.axes}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pubs: dict[str, object] = {}

    async def start(self, daemon: Daemon) -> None:
        def declare() -> None:
            self._pubs = {ax: zx.declare_advanced_publisher(
                self.a.z.session, topics.monitor(self.a.machine_id, ax), encoding=JSON,
                cache=zx.CacheConfig(max_samples=50),
                sample_miss_detection=zx.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None),
                publisher_detection=True) for ax in self.a.machine.axes}
        self.a.z.on_ready(declare)
        self._thread = threading.Thread(target=self._run, name="monitor", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        bufs = {ax: _Buffer() for ax in self.a.machine.axes}
        k, start = 0, time.time()
        while not self._stop.is_set():
            due = start + k * self.period_s
            now = time.time()
            if now > due + self.period_s:   # fell behind (a stall): skip, the skipped time is a gap
                self._flush_all(bufs)
                k, start = 0, now
                continue
            self._stop.wait(max(0.0, due - now))
            self._sample(bufs, due)
            k += 1
        self._flush_all(bufs)

    def _sample(self, bufs: dict[str, _Buffer], t_s: float) -> None:
        drv = self.a.drv
        drv.poll()
        snap = drv.snapshot()
        for ax, buf in bufs.items():
            s = snap.get(ax)
            if s is None or t_s - s.at_s > self.stale_s:
                self._flush(ax, buf)     # no fresh read: the block ends here, a gap follows
                continue
            buf.add(t_s, s)
            if len(buf) >= self.n:
                self._flush(ax, buf)

    def _flush_all(self, bufs: dict[str, _Buffer]) -> None:
        for ax, buf in bufs.items():
            self._flush(ax, buf)

    def _flush(self, ax: str, buf: _Buffer) -> None:
        if not len(buf):
            return
        pub = self._pubs.get(ax)
        if pub is not None:   # before the session is up nothing is published or counted
            st = buf.last.state
            blk = MonitorBlock(machine_id=self.a.machine_id, axis=ax, seq=self.seq[ax],
                               t0_s=buf.t0_s, rate_hz=self.rate_hz, gains=st.gains,
                               state="exciting" if buf.exciting else st.state,
                               activity=buf.activity, **buf.values)
            try:
                pub.put(blk.to_bytes())
                self.seq[ax] += 1
            except Exception as exc:   # session closing
                log.debug("monitor block of %s not published: %s", ax, exc)
        buf.reset()

    async def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        undeclare(*self._pubs.values())
