"""The capture file: MCAP layout, round trip, and clear rejection of damaged or foreign files."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from machdr.shared import capturefile
from machdr.shared.errors import CaptureFileError
from machdr.shared.messages import SIGNALS, SeriesBlock

from tests.agent.caphelp import recording, write


@pytest.fixture
def good(tmp_path):
    recs = [recording("velocity", 2500, 1), recording("position", 1800, 2)]
    return write(tmp_path / "cap.mcap", recs), recs


def test_round_trip_is_exact(good):
    path, recs = good
    cap = capturefile.read(path)
    assert list(cap.recordings) == ["velocity", "position"]
    assert cap.meta.capture_id == "m1-Y-test-000001" and not cap.meta.aborted and not cap.recovered
    for r in recs:
        got = cap.recordings[r.loop]
        assert got.sample_rate_hz == 1000.0 and not got.aborted
        for s in SIGNALS:
            np.testing.assert_array_equal(getattr(got, s), getattr(r, s))


def test_mcap_library_reads_it_with_json_schemas(good):
    path, recs = good
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        header = reader.get_header()
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert header.profile == "machdr.capture"
        assert {"/capture/meta", "/capture/end", "/axis/Y/velocity/series",
                "/axis/Y/position/plot"} <= topics
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        assert summary.chunk_indexes and all(ci.compression == "zstd"
                                             for ci in summary.chunk_indexes)
        n = 0
        for schema, _channel, msg in reader.iter_messages(topics=["/axis/Y/velocity/series"]):
            blk = SeriesBlock.model_validate_json(msg.data)
            assert json.loads(schema.data)["title"] == "machdr.SeriesBlock"
            assert len(blk.command) <= 1000
            n += len(blk.command)
        assert n == len(recs[0])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert set(meta) == {"machdr.capture", "machdr.capture_end"}
        flat = meta["machdr.capture"]   # what a generic MCAP tool shows, without our reader
        cap = capturefile.read(path)
        assert flat["machine_id"] == cap.meta.machine_id and flat["axis"] == "Y"
        assert float(flat["sample_rate_hz"]) == cap.meta.sample_rate_hz
        assert float(flat["kvp"]) == cap.meta.gains.kvp and flat["driver"] == cap.meta.driver
        assert json.loads(flat["excitation.velocity"]) == cap.meta.excitation["velocity"].model_dump(mode="json")
        assert flat["software_version"] and flat["capture_id"] == cap.meta.capture_id


def test_nan_survives_and_json_stays_standard(tmp_path):
    r = recording("velocity", 50)
    r.current_a[7] = np.nan
    path = write(tmp_path / "nan.mcap", [r], aborted=True, reason="non-finite current_a")
    cap = capturefile.read(path)
    assert np.isnan(cap.recordings["velocity"].current_a[7])
    assert cap.meta.aborted and cap.recordings["velocity"].aborted
    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages():
            json.loads(msg.data, parse_constant=lambda c: pytest.fail(f"non-standard {c}"))


@pytest.mark.slow
def test_truncation_anywhere_is_rejected_or_recovers_a_true_prefix(good, tmp_path):
    path, recs = good
    data = path.read_bytes()
    offsets = sorted(set(np.linspace(0, len(data) - 1, 120).astype(int)) | {len(data) - 1, 8, 9})
    cut = tmp_path / "cut.mcap"
    recovered = 0
    for off in offsets:
        cut.write_bytes(data[:off])
        with pytest.raises(CaptureFileError):
            capturefile.read(cut)
        try:
            cap = capturefile.read(cut, recover=True)
        except CaptureFileError:
            continue
        recovered += 1
        assert cap.recovered and cap.meta.aborted
        for loop, got in cap.recordings.items():
            want = next(r for r in recs if r.loop == loop)
            # complete-and-verified loops (cut inside the summary) keep their state; others abort
            assert got.aborted or (cap.end is not None and len(got) == len(want))
            for s in SIGNALS:  # never silently wrong: exactly the recorded prefix
                np.testing.assert_array_equal(getattr(got, s), getattr(want, s)[:len(got)])
    assert recovered > len(offsets) // 2


def test_flipped_bytes_never_give_wrong_data(good, tmp_path):
    path, recs = good
    data = bytearray(path.read_bytes())
    bad = tmp_path / "flip.mcap"
    rng = np.random.default_rng(3)
    for off in rng.integers(0, len(data), 60):
        d = bytearray(data)
        d[off] ^= 0x5A
        bad.write_bytes(bytes(d))
        try:
            cap = capturefile.read(bad)
        except CaptureFileError:
            continue
        for r in recs:  # accepted only if the damage was outside the data (e.g. the index)
            np.testing.assert_array_equal(cap.recordings[r.loop].command, r.command)


def test_foreign_and_garbage_files_are_rejected(tmp_path):
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="x")
        ch = w.register_channel("/x", "json", 0)
        w.add_message(ch, log_time=0, publish_time=0, data=b"{}")
        w.finish()
    with pytest.raises(CaptureFileError, match="not a Machine Dr. capture"):
        capturefile.read(other)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not an mcap file at all" * 10)
    with pytest.raises(CaptureFileError, match="not an MCAP file"):
        capturefile.read(junk)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(CaptureFileError):
        capturefile.read(empty, recover=True)
    with pytest.raises(CaptureFileError, match="no such"):
        capturefile.read(tmp_path / "missing.mcap")


def test_error_is_one_line_with_a_hint(good, tmp_path):
    path, _ = good
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(CaptureFileError) as e:
        capturefile.read(cut)
    line = e.value.oneline()
    assert "\n" not in line and "hint:" in line and "--recover" in line


def test_unfinished_writer_leaves_part_file_only(tmp_path):
    from machdr.shared.capturefile import CaptureWriter
    from tests.agent.caphelp import meta, block_slices
    w = CaptureWriter(tmp_path / "c.mcap", meta(loops=["velocity"]))
    for b in block_slices(recording("velocity", 3000), 1000):
        w.add_block(b)
    w._f.flush()
    assert not (tmp_path / "c.mcap").exists() and w.part.exists()
    with pytest.raises(CaptureFileError, match="truncated|incomplete"):
        capturefile.read(w.part)
    cap = capturefile.read(w.part, recover=True)
    assert len(cap.recordings["velocity"]) == 3000 and cap.recordings["velocity"].aborted
    w.close_incomplete()


# --- the writer as a context manager, and what it knows of the file it finished -------------

def _same_capture(a: capturefile.Capture, b: capturefile.Capture) -> None:
    assert a.meta == b.meta and a.end == b.end and a.path == b.path
    assert a.recovered == b.recovered and list(a.recordings) == list(b.recordings)
    for loop, ra in a.recordings.items():
        rb = b.recordings[loop]
        assert (ra.axis, ra.loop, ra.sample_rate_hz, ra.aborted, ra.reason, ra.extra) == \
            (rb.axis, rb.loop, rb.sample_rate_hz, rb.aborted, rb.reason, rb.extra)
        for s in SIGNALS:
            np.testing.assert_array_equal(getattr(ra, s), getattr(rb, s))   # NaN == NaN here


def test_the_writer_knows_size_sha256_and_content_of_what_it_wrote(tmp_path):
    from tests.agent.caphelp import block_slices, meta
    odd = recording("velocity", 2500, 4)
    odd.current_a[[3, 1500]] = [np.nan, np.inf]     # non-finite values survive the round trip
    odd.position[7] = -0.0
    with capturefile.CaptureWriter(tmp_path / "c.mcap", meta(loops=["velocity", "position"])) as w:
        for b in block_slices(odd, 1000):
            w.add_block(b)
        w.end_loop("velocity", True, "stopped early")
        w.begin_loop("position")                    # begun, never a block: not a recording
        path = w.finish(True, "stopped early")
    done = w.written
    assert done.path == path and done.size_bytes == path.stat().st_size
    assert done.sha256 == capturefile.sha256_file(path)
    _same_capture(done.capture, capturefile.read(path))
    assert list(done.capture.recordings) == ["velocity"] and done.capture.meta.aborted


def test_decoding_bytes_is_reading_the_file(good):
    path, _ = good
    _same_capture(capturefile.decode(path.read_bytes(), path), capturefile.read(path))
    with pytest.raises(CaptureFileError, match=r"^upload\.mcap: truncated"):
        capturefile.decode(path.read_bytes()[:-300], "upload.mcap")


def test_leaving_the_with_block_early_closes_the_file_and_keeps_the_part(tmp_path):
    from tests.agent.caphelp import block_slices, meta
    with pytest.raises(RuntimeError):
        with capturefile.CaptureWriter(tmp_path / "c.mcap", meta(loops=["velocity"])) as w:
            for b in block_slices(recording("velocity", 3000), 1000):
                w.add_block(b)
            raise RuntimeError("the driver failed")
    assert w._f.closed and not w.finished and w.written is None
    assert not (tmp_path / "c.mcap").exists()
    assert len(capturefile.read(w.part, recover=True).recordings["velocity"]) == 3000


def test_a_finish_that_fails_closes_the_file(tmp_path, monkeypatch):
    from tests.agent.caphelp import meta

    def full(fd):
        raise OSError(28, "No space left on device")
    with pytest.raises(OSError, match="No space left"):
        with capturefile.CaptureWriter(tmp_path / "c.mcap", meta(loops=["velocity"])) as w:
            w.add_block(recording("velocity", 1000))
            monkeypatch.setattr(capturefile.os, "fsync", full)
            w.finish(False)
    assert w._f.closed and w.part.exists() and not (tmp_path / "c.mcap").exists()


def _open_fds_on(target: str) -> list[str]:
    out = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            if os.readlink(f"/proc/self/fd/{fd}") == target:
                out.append(fd)
        except OSError:
            pass
    return out


@pytest.mark.skipif(not os.path.exists("/dev/full") or not os.path.isdir("/proc/self/fd"),
                    reason="needs Linux's /dev/full and /proc")
def test_a_constructor_that_cannot_write_closes_its_file(tmp_path):
    """A full disk at the first flush: before, the open file stayed referenced by the failed
    constructor's traceback (and held the disk's space) until a garbage collection."""
    from tests.agent.caphelp import meta
    (tmp_path / "c.mcap.part").symlink_to("/dev/full")   # every write: No space left on device
    before = _open_fds_on("/dev/full")
    with pytest.raises(OSError, match="No space left") as e:
        capturefile.CaptureWriter(tmp_path / "c.mcap", meta(loops=["velocity"]))
    assert e.value.__traceback__ is not None            # the traceback alive, the file closed
    assert _open_fds_on("/dev/full") == before
