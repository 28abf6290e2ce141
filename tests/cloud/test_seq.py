"""Recommendation sequence numbers: allocated in the history's write transaction, so two
overlapping tunes of one machine (two sync groups, two workers or two cloud processes on one
history) never issue the same seq, which the agent would drop as a replay."""

from __future__ import annotations

import multiprocessing as mp
import threading

import pytest

from machdr.cloud.pipeline import Pipeline
from machdr.cloud.store import Store

from tests.cloud import tunekit


@pytest.fixture(scope="module")
def modelled(tmp_path_factory):
    return tunekit.build(tmp_path_factory.mktemp("seq"))


def _check(store: Store, recs: dict) -> None:
    assert sorted(r.seq for r in recs.values()) == [1, 2], {a: r.seq for a, r in recs.items()}
    rows = {r["rec_id"]: r for r in store.recommendations("mcu5x")}
    assert set(rows) == {r.rec_id for r in recs.values()}
    for r in recs.values():   # what is stored is what is (signed and) published
        stored = {k: v for k, v in rows[r.rec_id]["payload"].items() if not k.startswith("_")}
        assert stored == r.model_dump(mode="json")
        assert rows[r.rec_id]["seq"] == r.seq


def _tune_at_once(pipe: Pipeline, axes) -> list:
    tunekit.Meet(pipe, len(axes))   # every tune computed before any is stored
    out, errors = [None] * len(axes), []

    def work(i, axis):
        try:
            out[i] = pipe.tune("mcu5x", axis)
        except BaseException as exc:   # noqa: BLE001 - reported below
            errors.append(exc)
    threads = [threading.Thread(target=work, args=(i, a)) for i, a in enumerate(axes)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(180)
    assert not errors, errors
    return out


def test_two_worker_threads_tuning_two_groups_get_distinct_consecutive_seqs(modelled, tmp_path):
    data = tunekit.copy(modelled, tmp_path / "data")
    store = Store(data / "history.db")
    pipe = Pipeline(tunekit.cfg(data), store, data)
    x, z = _tune_at_once(pipe, ("X", "Z"))
    _check(store, {"X": x, "Z": z})
    assert pipe.tune("mcu5x", "X") is None   # nothing new: no third recommendation
    store.close()


def test_one_group_tuned_twice_at_once_from_the_same_models_is_one_recommendation(modelled, tmp_path):
    data = tunekit.copy(modelled, tmp_path / "data")
    store = Store(data / "history.db")
    got = _tune_at_once(Pipeline(tunekit.cfg(data), store, data), ("X", "X"))
    assert sum(r is not None for r in got) == 1
    assert [r["seq"] for r in store.recommendations("mcu5x")] == [1]
    store.close()


def _tune_in_process(data, axis, barrier, out):
    store = Store(data / "history.db")
    pipe = Pipeline(tunekit.cfg(data), store, data)
    tunekit.Meet(pipe, 2, barrier)
    rec = pipe.tune("mcu5x", axis)
    out.put((axis, rec.model_dump_json()))
    store.close()


@pytest.mark.slow
def test_two_cloud_processes_on_one_history_get_distinct_consecutive_seqs(modelled, tmp_path):
    from machdr.shared.recommendation import Recommendation
    data = tunekit.copy(modelled, tmp_path / "data")
    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(2, timeout=180), ctx.Queue()
    procs = [ctx.Process(target=_tune_in_process, args=(data, a, barrier, out)) for a in ("X", "Z")]
    for p in procs:
        p.start()
    got = dict(out.get(timeout=240) for _ in procs)
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    store = Store(data / "history.db")
    _check(store, {a: Recommendation.model_validate_json(j) for a, j in got.items()})
    store.close()


def test_an_old_history_gets_its_seqs_and_keeps_one_per_machine(tmp_path):
    """m003 on a history written before it: seq from the payloads; of a duplicate pair (the bug)
    only the first keeps it; the next recommendation continues after the largest."""
    import sqlite3

    from sqlite_utils import Database

    from machdr.cloud.migrations import migrations
    path = tmp_path / "h.db"
    db = Database(sqlite3.connect(str(path), isolation_level=None))
    migrations.apply(db, stop_before="m003_recommendation_seq")
    for rid, mid, seq, at in (("r1", "m1", 1, 1.0), ("r2", "m1", 2, 2.0), ("r3", "m1", 2, 3.0),
                              ("r4", "m2", 1, 1.5)):
        db.execute("INSERT INTO recommendations (rec_id, machine_id, created_at, status, bw_hz, "
                   "payload) VALUES (?, ?, ?, 'published', 8.0, ?)",
                   [rid, mid, at, f'{{"seq": {seq}, "axes": []}}'])
    db.conn.close()
    s = Store(path)
    assert [(r["rec_id"], r["seq"]) for r in s.recommendations("m1")] == [("r1", 1), ("r2", 2),
                                                                          ("r3", None)]
    assert s.add_recommendation("r5", "m1", 8.0, {"axes": []}) == 3
    assert s.add_recommendation("r6", "m2", 8.0, {"axes": []}) == 2
    assert s.recommendations("m1")[-1]["payload"]["seq"] == 3
    assert s.add_recommendation("r5", "m1", 8.0, {"axes": []}) is None     # stored already
    with pytest.raises(sqlite3.IntegrityError):   # the index holds whatever writes the row
        with s.tx() as db:
            db.execute("UPDATE recommendations SET seq = 1 WHERE rec_id = 'r5'")
    s.close()


def test_the_same_group_tuned_from_the_same_models_twice_at_once_is_stored_once(tmp_path):
    s = Store(tmp_path / "h.db")
    p = {"axes": []}
    assert s.add_recommendation("a", "m1", 8.0, p, group=["X"], model_ids=[1]) == 1
    assert s.add_recommendation("b", "m1", 8.0, p, group=["X"], model_ids=[1]) is None
    assert s.add_recommendation("c", "m1", 8.0, p, group=["X"], model_ids=[2]) == 2
    rows = s.recommendations("m1")
    assert [r["rec_id"] for r in rows] == ["a", "c"] and rows[1]["model_ids"] == [2]
    assert all("_group" not in r["payload"] and r["group"] == ["X"] for r in rows)
    s.close()
