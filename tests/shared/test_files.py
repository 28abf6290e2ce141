"""write_atomic: the old content or the new, never a mix; fsynced before and after the rename;
no temporary file left behind, whatever fails."""

from __future__ import annotations

import os
import stat
import threading

import pytest

from machdr.shared import files
from machdr.shared.files import write_atomic


def _litter(folder):
    return [p.name for p in folder.iterdir() if p.suffix == ".tmp"]


def test_a_temporary_file_left_by_a_killed_writer_goes_with_the_next_write(tmp_path):
    p = tmp_path / "key"
    (tmp_path / "key.tmp").write_bytes(b"half a write")   # SIGKILL between write and rename
    os.chmod(tmp_path / "key.tmp", 0o644)
    write_atomic(p, b"secret", mode=0o600)
    assert p.read_bytes() == b"secret" and _litter(tmp_path) == []
    assert stat.S_IMODE(p.stat().st_mode) == 0o600       # not the stale file's mode


def test_replaces_the_content_and_leaves_nothing_else(tmp_path):
    p = tmp_path / "state.json"
    write_atomic(p, b"one")
    write_atomic(p, b"two")
    assert p.read_bytes() == b"two"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["state.json"]


def test_the_file_is_fsynced_before_the_rename_and_the_folder_after(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append("fsync folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync file")
        real_fsync(fd)

    def replace(a, b):
        events.append("replace")
        real_replace(a, b)
    monkeypatch.setattr(files.os, "fsync", fsync)
    monkeypatch.setattr(files.os, "replace", replace)
    write_atomic(tmp_path / "x", b"data")
    assert events == ["fsync file", "replace", "fsync folder"]


@pytest.mark.parametrize("failing", ["fsync", "replace"])
def test_a_failure_keeps_the_old_content_and_removes_the_temporary_file(tmp_path, monkeypatch,
                                                                       failing):
    p = tmp_path / "state.json"
    write_atomic(p, b"old")

    def boom(*a):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(files.os, failing, boom)
    with pytest.raises(OSError, match="No space left"):
        write_atomic(p, b"new")
    assert p.read_bytes() == b"old"
    assert _litter(tmp_path) == []


def test_an_interrupt_while_writing_removes_the_temporary_file(tmp_path, monkeypatch):
    def interrupted(fd):
        raise KeyboardInterrupt
    monkeypatch.setattr(files.os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_atomic(tmp_path / "x", b"data")
    assert list(tmp_path.iterdir()) == []


def test_mode_sets_the_permissions_of_a_secret(tmp_path):
    old = os.umask(0o022)
    try:
        write_atomic(tmp_path / "key", b"k", mode=0o600)
        write_atomic(tmp_path / "plain", b"p")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "key").stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "plain").stat().st_mode) == 0o644   # as open() makes it


def test_concurrent_writers_of_one_file_do_not_collide(tmp_path):
    p, errors = tmp_path / "seen.json", []

    def writer(i):
        try:
            for _ in range(50):
                write_atomic(p, str(i).encode() * 100)
        except Exception as exc:   # a shared temporary name would fail one of the renames
            errors.append(exc)
    threads = [threading.Thread(target=writer, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert p.read_bytes() in {str(i).encode() * 100 for i in range(4)}
    assert _litter(tmp_path) == []
