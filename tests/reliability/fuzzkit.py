"""Shared by test_fuzz_cloud.py and test_fuzz_agent.py: the batch sizes and memory bounds,
a log-record counter and the memory measurement (the event-loop thread for
daemons, `running`, is in testkit)."""

from __future__ import annotations

import functools
import gc
import logging
import os
import tempfile
import threading
import time
import tracemalloc
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from tests import testkit
from tests.testkit import LoopThread, running  # noqa: F401  (re-exported for the fuzz tests)


N = 10_000
WARMUP = 1_000
TRACED = 1_000
LEAK_BYTES = 1 << 20
RSS_BYTES = 64 << 20


# --- helpers -------------------------------------------------------------------------------------

def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def fast_dir(prefix: str) -> Path:
    """A scratch folder on tmpfs when there is one: the agent's audit log commits (fsyncs) once
    per refusal, 0.86 ms each on this VM's disk vs 0.03 ms on /dev/shm; the test is about
    refusals, not disk latency."""
    base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    return Path(tempfile.mkdtemp(prefix=prefix, dir=base))


class Refusals(logging.Handler):
    """Counts log records per logger, keeps a few samples; nothing per record is retained."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.count: Counter = Counter()
        self.samples: dict[str, list[str]] = {}
        self.multiline = 0
        self._lock2 = threading.Lock()

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        tag = f"{record.name}:{record.levelname}"
        with self._lock2:
            self.count[tag] += 1
            if "\n" in msg:
                self.multiline += 1
            s = self.samples.setdefault(tag, [])
            if len(s) < 5:
                s.append(msg[:300])

    def claim(self) -> "Refusals":
        """Detach pytest's own capture handler, which it adds to non-propagating loggers at the
        start of each test phase (it would keep every one of the 10k records)."""
        lg = logging.getLogger("machdr")
        for h in [h for h in lg.handlers if h is not self]:
            lg.removeHandler(h)
        return self

    def matching(self, tag: str) -> int:
        with self._lock2:
            return self.count[tag]


# testkit's bounded wait, polled fast: the batches below are timed through it
wait_until = functools.partial(testkit.wait_for, every_s=0.02)


@dataclass
class Measured:
    py_growth: int
    rss_growth: int
    seconds: float


def measure(batch, untraced=None) -> Measured:
    """Run ``untraced()`` (if given) and then ``batch()`` under tracemalloc; the growth of retained
    Python memory over ``batch`` and of RSS over both. (tracemalloc slows the agent's handlers
    ~8x, so there the first part of the batch runs untraced and only the tail is traced.)"""
    gc.collect()
    rss0, t0 = rss_bytes(), time.perf_counter()
    if untraced is not None:
        untraced()
        gc.collect()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    try:
        batch()
        gc.collect()
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    return Measured(after - before, rss_bytes() - rss0, time.perf_counter() - t0)


def report(name: str, n: int, m: Measured) -> None:
    print(f"\n{name}: {n} payloads in {m.seconds:.2f} s ({n / m.seconds:.0f}/s), "
          f"python +{m.py_growth / 1024:.0f} KiB, rss +{m.rss_growth / 2**20:.1f} MiB")


def assert_bounded(m: Measured, traced: int = N) -> None:
    leak = LEAK_BYTES * traced // N
    assert m.py_growth < leak, f"retained {m.py_growth} B of Python memory over {traced} payloads"
    assert m.rss_growth < RSS_BYTES, f"RSS grew {m.rss_growth / 2**20:.1f} MiB over the batch"
