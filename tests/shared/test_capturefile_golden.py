"""Golden capture files: files written by earlier versions (tests/data/golden/, made once by
``tests/shared/make_golden.py``) still decode to exactly what they decoded to when they were made.

A change to the capture format, the message models or the reader that would make an existing file
read differently, or not at all, fails here; so does a changed byte of the file itself.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from machdr.shared import capturefile
from machdr.shared.errors import CaptureFileError

from tests.shared.make_golden import GOLDEN, decoded, file_facts, layout

FILES = sorted(GOLDEN.glob("*.mcap"))


def _expected(path: Path) -> dict:
    return json.loads(path.with_suffix(".json").read_text())


def test_there_is_a_golden_file_of_schema_version_1():
    assert "capture-v1.mcap" in [p.name for p in FILES]
    assert all(p.stat().st_size < 200_000 for p in FILES)   # small, as committed files should be


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_the_file_is_the_one_committed(path):
    assert file_facts(path) == _expected(path)["file"], (
        f"{path.name} changed: golden files are never rewritten; restore it "
        f"(git checkout {path.relative_to(GOLDEN.parents[2])}) and make a new one beside it")


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_the_current_reader_decodes_it_as_when_it_was_made(path):
    want = _expected(path)["decoded"]
    got = decoded(path)
    assert got["meta"] == want["meta"]
    assert got["end"] == want["end"]
    for loop, rec in want["recordings"].items():
        assert got["recordings"][loop] == rec, loop
    assert got == want
    assert capturefile.read_meta(path).model_dump(mode="json") == {
        **want["meta"], "aborted": False, "reason": ""}


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_a_generic_mcap_reader_sees_the_same_layout(path):
    assert layout(path) == _expected(path)["mcap"]


def _chunks(path: Path) -> list[range]:
    """Byte ranges of the file's chunk records (CRC-protected, compressed messages)."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return [range(ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length)
            for ci in summary.chunk_indexes]


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_a_changed_byte_is_refused_or_changes_nothing_read(path, tmp_path):
    """~300 positions across the file, each byte inverted: a byte inside a chunk is always
    refused (CRC); any other is refused or outside what the reader uses (the summary section's
    copies and indexes, the metadata records generic tools show). Never different data."""
    data = path.read_bytes()
    want = _expected(path)["decoded"]
    chunks = _chunks(path)
    assert chunks and sum(len(c) for c in chunks) > len(data) // 2
    refused, harmless = 0, []
    for pos in range(7, len(data), len(data) // 300):
        bad = tmp_path / f"flip-{pos}.mcap"
        bad.write_bytes(data[:pos] + bytes([data[pos] ^ 0xFF]) + data[pos + 1:])
        try:
            got = decoded(bad)
        except CaptureFileError:
            refused += 1
        else:
            assert not any(pos in c for c in chunks), f"byte {pos} in a chunk changed unnoticed"
            assert got == want, f"byte {pos} changed what the file reads as"
            harmless.append(pos)
        finally:
            bad.unlink()
    assert refused > 0.8 * (refused + len(harmless)), (refused, harmless)
