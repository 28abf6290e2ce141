"""Publishing over a real in-process Zenoh router: spool, ack, cloud down then up, idempotence."""

from __future__ import annotations

import json
import time

import pytest

from machdr.agent import config, publish
from machdr.agent.cli import main
from machdr.agent.spool import Spool, SpoolEntry, manifest_for
from machdr.cloud.ingest import DirStore, Ingest
from machdr.shared import capturefile

from tests.agent.caphelp import recording, write
from tests.testkit import free_port

pytestmark = pytest.mark.slow

FAST = config.UploadSection(match_timeout_s=1.0, ack_timeout_s=3.0, attempts=2)


def run_cli(*argv) -> int:
    try:
        main(list(argv))
    except SystemExit as e:
        return int(e.code or 0)
    return 0


def _capture_json(capsys, *args) -> dict:
    rc = run_cli("capture", "--axis", "Y", "--loop", "velocity", "--duration-s", "1", "--json",
                 *args)
    out = capsys.readouterr().out
    assert rc == 0, out
    return json.loads(out)


def _upload_json(capsys, *args) -> dict:
    assert run_cli("upload", "--json", *args) == 0
    return json.loads(capsys.readouterr().out)


def test_capture_with_cloud_down_arrives_once_after_it_comes_up(zenoh_router, zenoh_client,
                                                                dirs, capsys, monkeypatch):
    monkeypatch.chdir(dirs["out"])
    common = ["--connect", zenoh_router, "--spool", str(dirs["spool"])]
    doc = _capture_json(capsys, *common)
    assert doc["published"] is False and doc["aborted"] is False
    assert "upload pending" in doc["upload"]
    spool = Spool(dirs["spool"])
    assert [e.capture_id for e in spool.pending()] == [doc["capture_id"]]

    store = DirStore(dirs["data"])
    with Ingest(zenoh_client(), store) as ingest:
        res = _upload_json(capsys, *common)
        assert res["results"][0]["published"] and res["pending"] == []
        assert ingest.wait_idle()
        again = _upload_json(capsys, *common)           # nothing left to send
        assert again["results"] == []
        # a re-send of the same file (e.g. the ack was lost) is acknowledged, not stored twice
        entry = spool.add(doc["files"][0])
        results = publish.flush(spool, zenoh_client(), "mcu5x", FAST)
        assert [r.ack.status for r in results] == ["duplicate"]
        assert ingest.wait_idle()
        assert (ingest.stats.stored, ingest.stats.duplicate) == (1, 1)
    rows = store.list()
    assert [r.capture_id for r in rows] == [doc["capture_id"]]
    stored = dirs["data"] / rows[0].path
    assert capturefile.sha256_file(stored) == entry.manifest.sha256
    assert capturefile.read(stored).meta.capture_id == doc["capture_id"]
    assert spool.pending() == [] and len(spool.acked()) == 2


def test_capture_published_directly_when_cloud_is_up(zenoh_router, zenoh_client, dirs, capsys,
                                                     monkeypatch):
    monkeypatch.chdir(dirs["out"])
    with Ingest(zenoh_client(), DirStore(dirs["data"])) as ingest:
        doc = _capture_json(capsys, "--connect", zenoh_router, "--spool", str(dirs["spool"]))
        assert doc["published"] is True and "acknowledged" in doc["upload"]
        assert ingest.wait_idle() and ingest.stats.stored == 1
    assert Spool(dirs["spool"]).pending() == []


def test_router_down_means_pending_not_failure(dirs, capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(dirs["out"])
    cfg = tmp_path / "agent.toml"
    cfg.write_text(f'[agent]\nspool_dir = "{dirs["spool"]}"\n[zenoh]\n'
                   f'connect = ["tcp/127.0.0.1:{free_port()}"]\nconnect_timeout_ms = 300\n')
    doc = _capture_json(capsys, "--config", str(cfg))
    assert doc["published"] is False and "router unreachable" in doc["upload"]
    assert len(Spool(dirs["spool"]).pending()) == 1


def test_large_file_goes_in_chunks_and_bad_file_is_rejected(zenoh_client, dirs, tmp_path):
    good = write(tmp_path / "big.mcap", [recording("velocity", 30000, 5)])
    spool = Spool(dirs["spool"], chunk_size=64 << 10)
    entry = spool.add(good)
    assert entry.manifest.n_chunks > 3
    # a file whose bytes arrive intact but which the reader refuses: rejected, kept aside
    cut = tmp_path / "cut" / "mcu5x-Y-cut.mcap"
    cut.parent.mkdir()
    cut.write_bytes(good.read_bytes()[:-200])
    man = manifest_for(good).model_copy(update={
        "capture_id": "m1-Y-cut", "size_bytes": cut.stat().st_size,
        "n_chunks": -(-cut.stat().st_size // (64 << 10)),
        "sha256": capturefile.sha256_file(cut), "chunk_size": 64 << 10})
    with Ingest(zenoh_client(), DirStore(dirs["data"])) as ingest:
        up = publish.Uploader(zenoh_client(), "m1", FAST)
        assert up.send(entry).ack.status == "stored"
        bad = up.send(SpoolEntry(man, cut))
        assert bad.ack.status == "rejected" and "truncated" in bad.ack.reason
        assert ingest.wait_idle()
        assert (ingest.stats.stored, ingest.stats.rejected) == (1, 1)


def test_no_subscriber_returns_quickly(zenoh_client, dirs, tmp_path):
    spool = Spool(dirs["spool"])
    spool.add(write(tmp_path / "a.mcap", [recording("velocity", 100)]))
    t0 = time.monotonic()
    res = publish.flush(spool, zenoh_client(), "m1", FAST)
    assert time.monotonic() - t0 < 2.5
    assert res[0].ack is None and "no cloud subscriber" in res[0].note
    assert len(spool.pending()) == 1


def test_a_capture_just_written_is_spooled_as_if_read_back(dirs, tmp_path):
    """The manifest made from what the writer knows equals the one made by reading and hashing
    the file; the spooled copy is the same file (nothing copied or hashed again)."""
    from tests.agent.caphelp import block_slices, meta
    with capturefile.CaptureWriter(tmp_path / "w.mcap", meta(loops=["velocity"])) as w:
        for b in block_slices(recording("velocity", 5000, 3), 1000):
            w.add_block(b)
        w.end_loop("velocity", False)
        path = w.finish(False)
    spool = Spool(dirs["spool"], chunk_size=4096)
    entry = spool.add(w.written)
    assert entry.manifest == manifest_for(path, 4096)
    assert entry.path.samefile(path)
    assert spool.add(w.written) == entry                 # idempotent
