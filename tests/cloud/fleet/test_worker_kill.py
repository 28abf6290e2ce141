"""A worker SIGKILLed in the middle of a job: another worker process finishes it once.

Two `machdr-cloud run --role worker` processes on one PostgreSQL history, jobs for two axes
(each its own sync group) queued as ingest queues them. The worker holding X's job is killed
while it runs; the other finishes Z, takes X once its lease ([store] lease_s) runs out, and the
history has exactly one model and one recommendation per axis, with seqs 1 and 2.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from machdr.cloud.store import Store
from machdr.shared import machine as machines, zconf

from tests.cloud import tunekit
from tests.cloud.fleet.fleetkit import Fleet
from tests.testkit import free_port, wait_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """Both loops of X and Z on the simulated TNC640 (made once)."""
    root = tmp_path_factory.mktemp("caps")
    m = machines.load(str(tunekit.machine_file(root)))
    return {a: tunekit.capture(m, a, root / a, duration_s=2.0) for a in ("X", "Z")}


def _queue(store: Store, data: Path, res, axis: str) -> str:
    """The capture stored and its job queued, as `--role ingest` does."""
    tunekit.store_capture(store, data, res, axis)
    jid = f"axis:mcu5x:{axis}:{res.capture_id}"
    assert store.add_job(jid, "identify+tune", "mcu5x", {"axis": axis})
    return jid


def test_a_killed_workers_job_is_finished_by_another_exactly_once(tmp_path, pg_server, captures):
    url = pg_server.create_db()
    fleet = Fleet(tmp_path, url)
    store = Store(url)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zconf.router([endpoint]):
        try:
            for name in ("w1", "w2"):
                fleet.start(name, "worker", connect=[endpoint], lease_s=2.0)
            wait_for(lambda: all("role worker" in fleet.log(n) for n in ("w1", "w2")), 30,
                     "both workers up")
            jobs = {a: _queue(store, tmp_path / "cloud-data", captures[a], a) for a in ("X", "Z")}
            held = wait_for(lambda: next((j for j in store.jobs() if j["job_id"] == jobs["X"]
                                          and j["state"] == "running"), None), 30, "X's job claimed")
            time.sleep(0.3)   # inside the job: identifying or tuning
            assert store.recommendations("mcu5x") == [] or all(
                r["group"] != ["X"] for r in store.recommendations("mcu5x"))
            pid = int(held["claimed_by"].split(":")[1])
            victim = next(n for n, p in fleet.procs.items() if p.pid == pid)
            fleet.stop(victim, signal.SIGKILL)
            t_kill = time.monotonic()
            wait_for(lambda: all(j["state"] == "done" for j in store.jobs()), 60,
                     "both jobs done by the surviving worker", every_s=0.1)
            took = time.monotonic() - t_kill
            survivor = next(iter(fleet.procs))
            print(f"killed {victim} holding X; {survivor} finished it {took:.1f} s later")
            done = {j["job_id"]: j for j in store.jobs()}
            assert done[jobs["X"]]["attempts"] == 2
            assert done[jobs["X"]]["claimed_by"].split(":")[1] == str(fleet.procs[survivor].pid)
            recs = store.recommendations("mcu5x")
            assert sorted(tuple(r["group"]) for r in recs) == [("X",), ("Z",)]   # one per group
            assert sorted(r["seq"] for r in recs) == [1, 2]                      # no seq twice
            assert sorted(m["axis"] for m in store.models("mcu5x")) == ["X", "Z"]
            assert "resuming identify+tune job" in fleet.log(survivor)
        finally:
            fleet.stop_all()
            store.close()
