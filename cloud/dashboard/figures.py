"""The report's figures, drawn on demand for the dashboard and kept while the history is the same.

Drawing reuses :mod:`machdr.cloud.report` (which draws with :mod:`machdr.cloud.plots`): an axis's
Bode and closed-loop figures come from ``report.axis_part``, the circle tests from
``report.circle_figures``. The cache key names what the figure depends on (latest model,
recommendation, capture count), so a new capture or recommendation draws again.
"""

from __future__ import annotations

import re
import threading
from collections import OrderedDict
from pathlib import Path

NAME = re.compile(r"^(bode|position_loop)_([A-Za-z0-9]{1,8})\.png$|^circle_([A-Za-z]{2})\.png$")
KEEP = 48   # cached figure sets (one per axis or per machine's circle tests)


class Figures:
    def __init__(self, store, data_dir: Path, machine_of):
        self.store, self.data_dir, self.machine_of = store, Path(data_dir), machine_of
        self._cache: OrderedDict[tuple, dict[str, bytes]] = OrderedDict()
        self._lock = threading.Lock()
        self._drawing: dict[tuple, threading.Lock] = {}

    def _key(self, mid: str, what: str) -> tuple:
        """What a figure depends on: the models, the newest recommendation and its status, and
        the captures (their ids, not only how many: a verification capture redraws)."""
        recs = self.store.recommendations(mid)
        models = self.store.latest_models(mid)
        caps = tuple(c["capture_id"] for c in self.store.captures(mid))
        return (mid, what, tuple(sorted((a, m["model_id"]) for a, m in models.items())),
                (recs[-1]["rec_id"], recs[-1]["status"]) if recs else None, caps)

    def data(self, mid: str, what: str) -> dict | None:
        """The plots of an axis (``what`` = its letter) or the circle tests (``circle``) as JSON
        for the browser's interactive plots; cached like the PNGs."""
        key = ("data",) + self._key(mid, what)
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key].get("data")
        from machdr.cloud import report
        machine = self.machine_of(mid)
        if machine is None:
            return None
        if what == "circle":
            rec = next((r for r in reversed(self.store.recommendations(mid))
                        if (r["design"] or {}).get("circle")), None)
            out = report.circle_plot_data(machine, rec) if rec else None
        elif what in machine.axes:
            out = report.axis_plot_data(self.store, self.data_dir, machine, what)
        else:
            out = None
        with self._lock:
            self._cache[key] = {"data": out}
            while len(self._cache) > KEEP:
                self._cache.popitem(last=False)
        return out

    def get(self, mid: str, name: str) -> bytes | None:
        """PNG bytes of ``name`` (bode_X.png, position_loop_X.png, circle_XY.png) or None."""
        m = NAME.match(name)
        if not m:
            return None
        what = m.group(2) if m.group(2) else "circle"
        key = self._key(mid, what)
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key].get(name)
            gate = self._drawing.setdefault(key, threading.Lock())
        with gate:   # one drawing per key; others wait for it
            with self._lock:
                if key in self._cache:
                    return self._cache[key].get(name)
            figs = self._draw(mid, what)
            with self._lock:
                self._cache[key] = figs
                self._drawing.pop(key, None)
                while len(self._cache) > KEEP:
                    self._cache.popitem(last=False)
        return figs.get(name)

    def _draw(self, mid: str, what: str) -> dict[str, bytes]:
        from machdr.cloud import report
        machine = self.machine_of(mid)
        if machine is None:
            return {}
        if what == "circle":
            rec = next((r for r in reversed(self.store.recommendations(mid))
                        if (r["design"] or {}).get("circle")), None)
            figs, _ = report.circle_figures(machine, rec)
        else:
            if what not in machine.axes:
                return {}
            figs = report.axis_part(self.store, self.data_dir, machine, what).figures
        return {f.name: f.data for f in figs}
