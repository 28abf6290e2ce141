"""A cloud data folder with identified models of mcu5x's X and Z, tuned as two sync groups.

The machine file is the built-in mcu5x with ``sync_groups = []``, so X and Z are groups of their
own and two tunes of one machine can overlap (two worker threads, or two cloud processes on one
history). Captures come from the simulated TNC640 through ``agent.capture``, are stored the way
ingest stores them, and identified by the cloud's ``Pipeline``.
"""

from __future__ import annotations

import hashlib
import shutil
import threading
from pathlib import Path

from machdr.cloud import config as cloud_config
from machdr.cloud.pipeline import Pipeline
from machdr.cloud.store import Store
from machdr.shared import machine as machines

BUILTIN = Path(machines.__file__).with_name("machines") / "mcu5x.toml"


def machine_file(folder: Path) -> Path:
    text = BUILTIN.read_text().replace('sync_groups = [["X", "Y", "Z", "A", "C"]]', "sync_groups = []")
    assert "sync_groups = []" in text
    p = folder / "mcu5x-ungrouped.toml"
    p.write_text(text)
    return p


def cfg(data: Path, **tuning):
    return cloud_config.parse({"cloud": {"data_dir": str(data)},
                               "machines": {"mcu5x": {"file": str(data / "mcu5x-ungrouped.toml")}},
                               "tuning": tuning})


def capture(m, axis: str, out: Path, gains=None, seed: int = 7, duration_s: float = 2.5):
    """A capture of both loops of ``axis`` on the simulated TNC640 (at ``gains`` if given)."""
    from machdr.agent.capture import plan_capture, run
    from machdr.agent.config import AgentConfig
    from machdr.simulator.tnc640 import SimulatedTNC640
    with SimulatedTNC640(m, realism=True, seed=seed) as sim:
        if gains is not None:
            sim.write_gains(axis, gains)
        plan = plan_capture(m, axis, ["velocity", "position"], AgentConfig(), sim.read_gains(axis),
                            sim.read_state(axis).position, duration_s=duration_s)
        plan.check()
        return run(sim, plan, out)


def store_capture(store: Store, data: Path, res, axis: str) -> None:
    """A capture's file copied under ``data``/captures and its row stored, as ingest does."""
    rel = Path("captures") / "mcu5x" / axis / res.path.name
    (data / rel).parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(res.path, data / rel)
    blob = (data / rel).read_bytes()
    store.add_capture(res.capture_id, "mcu5x", axis, ["velocity", "position"],
                      hashlib.sha256(blob).hexdigest(), str(rel), len(blob), False,
                      res.meta.model_dump(mode="json"))


def build(root: Path, axes=("X", "Z"), duration_s: float = 2.5) -> Path:
    """``root``/data with the machine file, the captures and one model per axis; returns it."""
    from machdr.agent.capture import plan_capture, run
    from machdr.agent.config import AgentConfig
    from machdr.simulator.tnc640 import SimulatedTNC640
    data = root / "data"
    data.mkdir(parents=True)
    m = machines.load(str(machine_file(data)))
    store = Store(data / "history.db")
    pipe = Pipeline(cfg(data), store, data)
    with SimulatedTNC640(m, realism=True, seed=7) as sim:
        for axis in axes:
            plan = plan_capture(m, axis, ["velocity", "position"], AgentConfig(), sim.read_gains(axis),
                                sim.read_state(axis).position, duration_s=duration_s)
            plan.check()
            res = run(sim, plan, root / "caps")
            store_capture(store, data, res, axis)
            assert "model_id" in pipe.identify("mcu5x", axis)
    store.close()
    return data


def copy(data: Path, dest: Path) -> Path:
    """A fresh copy of a built data folder (each test tunes its own history)."""
    shutil.copytree(data, dest)
    return dest


class Meet:
    """Holds every tune of ``pipe`` once its recommendation is built, until ``n`` have got
    there, so the tunes overlap exactly where they race: between tuning and storing."""

    def __init__(self, pipe: Pipeline, n: int, barrier=None):
        self.barrier = barrier or threading.Barrier(n, timeout=120)
        build = pipe.recommendation

        def met(*a, **kw):
            rec = build(*a, **kw)
            self.barrier.wait()
            return rec
        pipe.recommendation = met
