"""The service's recommendation carries the run-to-run spread of a capture plan's repeats
(docs/daemons.md, "Repeats and the run-to-run spread"): the cloud's Pipeline on a real history
(SQLite and PostgreSQL), with captures stored as ingest stores them; through real Zenoh in
tests/cloud/test_service_spread_zenoh.py.

Three captures of X (mcu5x with every axis its own sync group) at one position in one plan:
the first two are identified and wait, the third is tuned, and its recommendation carries
``spread`` with n = 3 and the coherence, equal to what the CLI (``tune caps/*.mcap``) computes
from the same files. A single capture gives today's recommendation, without ``spread``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from machdr.agent.capture import new_plan_id, plan_slots
from machdr.cloud import engine, spread
from machdr.cloud.pipeline import Pipeline
from machdr.cloud.store import Store
from machdr.shared import capturefile
from machdr.shared import machine as machines

from tests.cloud import tunekit
from tests.cloud.fleet.pgkit import pg_server  # noqa: F401  (the session's PostgreSQL server)

def _capture(m, out: Path, seed: int, slot=None):
    from machdr.agent.capture import plan_capture, run
    from machdr.agent.config import AgentConfig
    from machdr.simulator.tnc640 import SimulatedTNC640
    with SimulatedTNC640(m, realism=True, seed=seed) as sim:
        plan = plan_capture(m, "X", ["velocity", "position"], AgentConfig(), sim.read_gains("X"),
                            sim.read_state("X").position, duration_s=1.0)
        plan.check()
        return run(sim, plan, out, capture_plan=slot)


def store_capture(store: Store, data: Path, res) -> None:
    """As ingest stores a capture: the file under data/captures, then its row."""
    rel = Path("captures") / "mcu5x" / "X" / res.path.name
    (data / rel).parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(res.path, data / rel)
    blob = (data / rel).read_bytes()
    store.add_capture(res.capture_id, "mcu5x", "X", ["velocity", "position"],
                      hashlib.sha256(blob).hexdigest(), str(rel), len(blob), False,
                      res.meta.model_dump(mode="json"))


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    root = tmp_path_factory.mktemp("svcspread")
    m = machines.load(str(tunekit.machine_file(root)))
    slots = plan_slots(new_plan_id("mcu5x", "X"), 1, 3)
    planned = [_capture(m, root / "caps", seed, slot) for seed, slot in zip((1, 2, 3), slots)]
    single = _capture(m, root / "caps", 4)
    return root, planned, single


def _pipe(root: Path, tmp: Path, where: str | None = None) -> tuple[Pipeline, Store, Path]:
    """The cloud's pipeline over a fresh history (``where``: a PostgreSQL URL; default the
    SQLite file in the data dir) and the data dir its capture files live in."""
    data = tmp / "data"
    data.mkdir()
    shutil.copyfile(root / "mcu5x-ungrouped.toml", data / "mcu5x-ungrouped.toml")
    store = Store(where or data / "history.db")
    return Pipeline(tunekit.cfg(data), store, data), store, data


@pytest.fixture(params=["sqlite", "postgresql"])
def where(request):
    """The history's backend: SQLite (None: the file in the data dir) or a PostgreSQL database
    on the test server (a worker's view of a fleet's history)."""
    return None if request.param == "sqlite" else request.getfixturevalue("pg_server").create_db()


def test_the_plans_last_repeat_is_tuned_with_the_spread_of_all_three(captures, tmp_path, where):
    root, planned, _ = captures
    assert all(r.meta.capture_plan.plan_id == planned[0].meta.capture_plan.plan_id for r in planned)
    pipe, store, data = _pipe(root, tmp_path, where)
    recs = []
    for res in planned:
        store_capture(store, data, res)
        assert "model_id" in pipe.identify("mcu5x", "X")
        recs.append(pipe.tune("mcu5x", "X"))
    assert recs[:2] == [None, None]                 # the plan is not complete: no recommendation
    rec = recs[2]
    assert rec is not None and len(store.recommendations("mcu5x")) == 1
    sp = rec.axes[0].spread
    assert sp is not None and sp.sets == 3
    assert sp.capture_ids == [r.capture_id for r in planned]
    assert all(q.n == 3 for q in sp.gains.values()) and {"kpp", "kvp", "kvi"} <= set(sp.gains)
    assert set(sp.params) >= {"je", "be", "mode_hz", "damping"}
    assert 0 < sp.coherence_min <= sp.coherence_mean <= 1
    assert sp.position == pytest.approx(planned[-1].meta.start_position)
    # stored as published, and in the stored design
    row = store.recommendations("mcu5x")[0]
    assert row["payload"]["axes"][0]["spread"]["sets"] == 3
    assert row["design"]["axes"][0]["spread"]["sets"] == 3
    # the CLI's rule on the same files: the same spread of the identified parameters
    m = pipe.machine("mcu5x")
    caps = [capturefile.read(r.path) for r in planned]
    cli = spread.repeat_spreads(m, caps, engine.identify_captures(m, caps),
                                structure=pipe.cfg.tuning.structure)["X"]
    for k, q in cli.params.items():
        assert sp.params[k].mean == pytest.approx(q.mean, rel=1e-9), k
    assert sp.coherence_min == pytest.approx(cli.coherence_min)
    # the report of the history shows it
    from machdr.cloud.report import axis_part
    from machdr.cloud.reportpage import _axis_html
    html = _axis_html(axis_part(store, data, m, "X"))
    assert "Run-to-run spread" in html and "3 capture sets at one position" in html
    store.close()


def test_a_single_capture_gives_a_recommendation_without_spread(captures, tmp_path):
    root, _, single = captures
    assert single.meta.capture_plan is None
    assert "capture_plan" not in json.loads(single.meta.model_dump_json())   # today's bytes
    pipe, store, data = _pipe(root, tmp_path)
    store_capture(store, data, single)
    assert "model_id" in pipe.identify("mcu5x", "X")
    rec = pipe.tune("mcu5x", "X")
    assert rec is not None and rec.axes[0].spread is None
    assert "spread" not in json.loads(rec.to_bytes())["axes"][0]
    assert store.captures("mcu5x", "X")[0]["plan_id"] is None


def test_a_plan_of_two_positions_is_designed_at_its_last_with_that_positions_spread(captures, tmp_path):
    from machdr.agent.capture import AxisCapture
    from machdr.agent.config import AgentConfig
    from machdr.simulator.tnc640 import SimulatedTNC640
    root, _, _ = captures
    pipe, store, data = _pipe(root, tmp_path)
    m = pipe.machine("mcu5x")
    slots = plan_slots(new_plan_id("mcu5x", "X"), 2, 2)
    recs, taken = [], []
    for seed, (slot, where_m) in enumerate(zip(slots, (-0.05, -0.05, 0.05, 0.05)), start=11):
        with SimulatedTNC640(m, realism=True, seed=seed) as sim:
            res = AxisCapture(m, "X", ["velocity", "position"], AgentConfig(), duration_s=1.0,
                              position=where_m, capture_plan=slot).run(sim, tmp_path / "caps")
        taken.append(res)
        store_capture(store, data, res)
        assert "model_id" in pipe.identify("mcu5x", "X")
        recs.append(pipe.tune("mcu5x", "X"))
    assert recs[:3] == [None] * 3 and recs[3] is not None      # one recommendation per plan
    sp = recs[3].axes[0].spread
    assert sp.sets == 2 and sp.capture_ids == [r.capture_id for r in taken[2:]]
    assert sp.position == pytest.approx(0.05, abs=1e-5)        # the newest capture's position
    # the plan's other position is a case the design holds on (its stored model reused)
    design = store.recommendations("mcu5x")[0]["design"]["axes"][0]
    assert [c["label"] for c in design["cases"]] == ["nominal", "measured -50 mm"]
    assert design["cases"][1]["position_mm"] == pytest.approx(-50.0, abs=0.01)
    assert design["predicted"]["worst"]["cases"] == 2
    store.close()


def test_a_plan_cut_off_by_an_aborted_capture_is_tuned_from_what_it_completed(captures, tmp_path):
    root, planned, _ = captures
    pipe, store, data = _pipe(root, tmp_path)
    recs = []
    for res in planned[:2]:
        store_capture(store, data, res)
        assert "model_id" in pipe.identify("mcu5x", "X")
        recs.append(pipe.tune("mcu5x", "X"))
    assert recs == [None, None]                      # waiting for the plan's third capture
    # the third comes in aborted (the operator stopped it): the plan is over
    third = planned[2]
    store.add_capture("aborted-" + third.capture_id, "mcu5x", "X", ["velocity"], "0" * 64,
                      "captures/none.mcap", 0, True, third.meta.model_dump(mode="json"))
    assert pipe.identify("mcu5x", "X") is None       # nothing new to identify ...
    rec = pipe.tune("mcu5x", "X")                    # ... but the plan's two are tuned
    assert rec is not None and rec.axes[0].spread.sets == 2
    assert rec.axes[0].spread.capture_ids == [r.capture_id for r in planned[:2]]
    assert pipe.tune("mcu5x", "X") is None           # once
    store.close()
