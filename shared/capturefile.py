"""Capture files: one MCAP file per capture, written block by block, read back into typed data.

Layout (docs/capture.md): profile ``machdr.capture``; JSON channels whose JSON Schemas are generated
from :mod:`machdr.shared.messages`::

    /capture/meta              CaptureMeta   (first message; also metadata record "machdr.capture")
    /axis/<A>/<loop>/series    SeriesBlock   (``block`` samples per message, the source of truth)
    /axis/<A>/<loop>/plot      PlotSample    (decimated, one sample per message, for Foxglove plots)
    /axis/<A>/steady/series    SeriesBlock   (the constant-speed segments, a velocity-loop run; and
    /axis/<A>/steady/plot      PlotSample     its plot; only in captures that ran them)
    /capture/end               CaptureEnd    (last message; also metadata record "machdr.capture_end")

zstd chunks, chunk and data-section CRCs on. The writer flushes a chunk after every block, so a
killed process loses at most the block in flight, and writes to ``<name>.part`` until the end
record is down, then renames. The strict reader accepts only complete files whose per-loop sha256
digests match the end record; ``recover=True`` returns the complete prefix of an interrupted file,
every loop marked aborted.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.exceptions import InvalidMagic
from mcap.records import Channel, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .driver import Recording
from .errors import CaptureFileError
from .files import fsync_dir
from .gains import Gains
from .messages import (SIGNALS, CaptureEnd, CaptureMeta, LoopEnd, MessageError, PlotSample,
                       SeriesBlock)

PROFILE = "machdr.capture"
META_TOPIC = "/capture/meta"
END_TOPIC = "/capture/end"
STEADY = "steady"   # the run name (topic part, writer key) of the constant-speed segments
_SERIES = re.compile(r"^/axis/([A-Za-z]+)/(velocity|position|steady)/series$")
_RECORD_LIMIT = 256 << 20  # a corrupt length field must not make us allocate gigabytes


def series_topic(axis: str, loop: str) -> str:
    """The series topic of a loop's chirp, or of the constant-speed run (``loop`` = STEADY)."""
    return f"/axis/{axis}/{loop}/series"


def plot_topic(axis: str, loop: str) -> str:
    return f"/axis/{axis}/{loop}/plot"


def digest(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the float64 little-endian bytes of the signals in SIGNALS order (NaN canonical)."""
    h = hashlib.sha256()
    for name in SIGNALS:
        a = np.asarray(arrays[name], dtype="<f8")
        h.update(np.where(np.isnan(a), np.nan, a).astype("<f8").tobytes())
    return h.hexdigest()


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for piece in iter(lambda: f.read(1 << 20), b""):
            h.update(piece)
    return h.hexdigest()


def _software_version() -> str:
    try:
        from importlib.metadata import version
        return version("machdr")
    except Exception:  # running from a checkout without an install
        return "0+unknown"


# --- writing ---------------------------------------------------------------------------------

class _LoopState:
    def __init__(self, t0_ns: int):
        self.t0_ns = t0_ns
        self.n = 0
        self.seq = 0
        self.parts: dict[str, list[np.ndarray]] = {s: [] for s in SIGNALS}
        self.end: LoopEnd | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        """Every sample so far, one array per signal (the blocks joined once, kept joined)."""
        out = {s: np.concatenate(p) if p else np.zeros(0) for s, p in self.parts.items()}
        self.parts = {s: [a] for s, a in out.items()}
        return out


class _HashedStream:
    """The part file as the MCAP writer sees it: every byte written is hashed on its way, so the
    finished file's sha256 and size are known without reading it back."""

    def __init__(self, f):
        self._f, self._h, self.size = f, hashlib.sha256(), 0

    def write(self, data) -> int:
        self._h.update(data)
        self.size += memoryview(data).nbytes
        return self._f.write(data)

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        self._f.flush()

    def hexdigest(self) -> str:
        return self._h.hexdigest()


class CaptureWriter:
    """Streams one capture into ``path`` (via ``path.part``); call :meth:`finish` exactly once.

        with CaptureWriter(path, meta) as w:
            w.add_block(block) ...; w.end_loop(loop, aborted, reason)
            w.finish(aborted, reason)            # -> path; w.written: size, sha256, the Capture

    As a context manager the file is closed on every path: a block that leaves without
    :meth:`finish` (an exception, a full disk in ``finish`` itself) closes it incomplete, leaving
    the ``.part`` that ``read(..., recover=True)`` reads. A constructor that fails (a full disk
    at the first flush) closes its file before raising.

    ``plot_rate_hz`` sets the decimated plot channel's rate (0 turns it off); ``flush_blocks``
    closes a chunk after every block (recoverability over a few percent of file size).
    """

    def __init__(self, path: str | Path, meta: CaptureMeta, *, chunk_size: int = 1 << 20,
                 plot_rate_hz: float = 1000.0, flush_blocks: bool = True,
                 compression: CompressionType = CompressionType.ZSTD):
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self.meta = meta
        self.finished = False
        self.written: Written | None = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.part, "wb")
        try:
            self._out = _HashedStream(self._f)
            self._w = Writer(self._out, chunk_size=chunk_size, compression=compression,
                             enable_data_crcs=True)
            self._w.start(profile=PROFILE, library=f"machdr {_software_version()}")
            self._flush = flush_blocks
            self._step = (max(1, int(round(meta.sample_rate_hz / plot_rate_hz)))
                          if plot_rate_hz > 0 else 0)
            self._schemas: dict[str, int] = {}
            self._channels: dict[str, int] = {}
            self._loops: dict[str, _LoopState] = {}
            self._w.add_metadata("machdr.capture", _flat_meta(meta))
            self._put(META_TOPIC, CaptureMeta, meta, time_ns(), 0)
            self._w.flush()
        except BaseException:
            # nobody holds this writer yet: an open file here would stay open (holding a full
            # disk's space) for as long as the exception's traceback lives
            self.close_incomplete()
            raise

    def __enter__(self) -> "CaptureWriter":
        return self

    def __exit__(self, *exc) -> None:
        if not self.finished:
            self.close_incomplete()

    def _channel(self, topic: str, model) -> int:
        if topic not in self._channels:
            if model.NAME not in self._schemas:
                self._schemas[model.NAME] = self._w.register_schema(
                    name=model.NAME, encoding="jsonschema", data=model.schema_bytes())
            self._channels[topic] = self._w.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schemas[model.NAME],
                metadata={"capture_id": self.meta.capture_id, "axis": self.meta.axis})
        return self._channels[topic]

    def _put(self, topic: str, model, msg, t_ns: int, seq: int) -> None:
        self._w.add_message(self._channel(topic, model), log_time=t_ns, publish_time=t_ns,
                            sequence=seq, data=msg.to_bytes())

    def begin_loop(self, loop: str) -> None:
        """Start a loop's series (or, ``loop`` = STEADY, the constant-speed run's)."""
        if loop in self._loops:
            raise CaptureFileError(f"loop {loop!r} is already in this capture")
        self._loops[loop] = _LoopState(time_ns())

    def add_block(self, rec: Recording, run: str | None = None) -> None:
        """Append the samples of ``rec`` (one block) to its loop's series, or to the run ``run``
        (STEADY: the constant-speed segments, recorded in the velocity loop)."""
        key = run or rec.loop
        if key not in self._loops:
            self.begin_loop(key)
        st = self._loops[key]
        arrays = {s: np.asarray(getattr(rec, s), dtype=float).ravel() for s in SIGNALS}
        n = arrays["command"].size
        if any(a.size != n for a in arrays.values()):
            raise CaptureFileError(f"block {st.seq} of loop {rec.loop}: signals differ in length",
                                   hint="the driver returned an inconsistent block")
        fs = self.meta.sample_rate_hz
        t0 = st.t0_ns + int(round(st.n * 1e9 / fs))
        # model_construct: the values are ours and already typed (floats from numpy); validating
        # 5000 floats per block would double the write time
        block = SeriesBlock.model_construct(loop=rec.loop, seq=st.seq, start=st.n, t0_ns=t0,
                                            sample_rate_hz=fs,
                                            **{s: arrays[s].tolist() for s in SIGNALS})
        self._put(series_topic(self.meta.axis, key), SeriesBlock, block, t0, st.seq)
        if self._step:
            self._plot(key, rec.loop, st, arrays, n)
        for s in SIGNALS:
            st.parts[s].append(arrays[s])
        st.n += n
        st.seq += 1
        if self._flush:
            self._w.flush()

    def _plot(self, key: str, loop: str, st: _LoopState, arrays: dict, n: int) -> None:
        fs = self.meta.sample_rate_hz
        first = (-st.n) % self._step
        topic = plot_topic(self.meta.axis, key)
        idx = np.arange(first, n, self._step)
        cols = [arrays[s][idx].tolist() for s in SIGNALS]
        for j, i in enumerate(idx.tolist()):
            k = st.n + i
            t_ns = st.t0_ns + int(round(k * 1e9 / fs))
            msg = PlotSample.model_construct(loop=loop, t_s=k / fs,
                                             **{s: cols[c][j] for c, s in enumerate(SIGNALS)})
            self._put(topic, PlotSample, msg, t_ns, k // self._step)

    def end_loop(self, loop: str, aborted: bool, reason: str = "") -> LoopEnd:
        if loop not in self._loops:
            self.begin_loop(loop)
        st = self._loops[loop]
        st.end = LoopEnd(loop="velocity" if loop == STEADY else loop, n_samples=st.n, n_blocks=st.seq, aborted=aborted,
                         reason=reason, digest=digest(st.arrays()))
        return st.end

    def samples(self, loop: str) -> int:
        return self._loops[loop].n if loop in self._loops else 0

    def finish(self, aborted: bool, reason: str = "", gains_after: Gains | None = None,
               gains_restored: bool = False) -> Path:
        """Write the end record, close, fsync and rename to the final name; returns the path.

        Then :attr:`written` holds the file's size and sha256 (hashed as it was written) and
        the :class:`Capture` that :func:`read` would return, made from the samples in hand.
        """
        for loop, st in self._loops.items():
            if st.end is None:
                self.end_loop(loop, aborted=True, reason=reason or "not ended")
        steady = self._loops.get(STEADY)
        end = CaptureEnd(capture_id=self.meta.capture_id,
                         loops={lp: st.end for lp, st in self._loops.items() if lp != STEADY},
                         aborted=aborted, reason=reason, gains_after=gains_after,
                         gains_restored=gains_restored,
                         steady=steady.end if steady is not None else None)
        self._put(END_TOPIC, CaptureEnd, end, time_ns(), 0)
        self._w.add_metadata("machdr.capture_end", {"capture_id": end.capture_id,
                                                    "aborted": str(aborted).lower(),
                                                    "end_json": end.model_dump_json()})
        self._w.finish()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self.part, self.path)
        fsync_dir(self.path.parent)
        self.finished = True
        self.written = Written(self.path, self._out.size, self._out.hexdigest(), self._capture(end))
        return self.path

    def _capture(self, end: CaptureEnd) -> Capture:
        """What :func:`read` returns for the finished file (the loops with blocks, in order)."""
        m = self.meta
        recordings = {
            loop: Recording(axis=m.axis, loop=st.end.loop, sample_rate_hz=m.sample_rate_hz,
                            aborted=st.end.aborted, reason=st.end.reason,
                            extra={"capture_id": m.capture_id, "t0_ns": st.t0_ns}, **st.arrays())
            for loop, st in self._loops.items() if st.seq}
        steady = recordings.pop(STEADY, None)
        return Capture(meta=m.model_copy(update={"aborted": end.aborted, "reason": end.reason}),
                       recordings=recordings, end=end, path=self.path, steady=steady)

    def close_incomplete(self) -> Path:
        """Close without an end record (only when finish itself failed); leaves ``.part``.

        A close that fails too (the buffer cannot be flushed to a full disk) still releases
        the file; that second error is not raised over the first."""
        if not self._f.closed:
            try:
                self._f.close()
            except OSError:
                pass
        return self.part


def time_ns() -> int:
    import time
    return time.time_ns()


# --- reading ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Capture:
    """A capture read back: metadata and one Recording per loop name ("velocity", "position");
    ``steady``: the constant-speed run (``meta.steady`` says where its holds are), if any."""

    meta: CaptureMeta
    recordings: dict[str, Recording]
    end: CaptureEnd | None
    path: Path
    recovered: bool = False
    steady: Recording | None = None


@dataclass(frozen=True)
class Written:
    """A capture file just finished, as its writer knows it: size and sha256 hashed while writing,
    and its content as :func:`read` would decode it. Whoever has this (the spool, the agent's
    verification) needs neither to read the file back nor to hash it again."""

    path: Path
    size_bytes: int
    sha256: str
    capture: Capture


class _Blocks:
    def __init__(self):
        self.blocks: list[SeriesBlock] = []
        self.n = 0          # samples in the contiguous blocks so far
        self.broken = ""  # why the series stopped being contiguous


def read(path: str | Path, *, recover: bool = False) -> Capture:
    """Read a capture file into typed data.

    Strict (default): the file must be complete (footer, end record, digests); anything else is a
    CaptureFileError naming the problem. ``recover=True``: return the complete blocks of an
    interrupted file, every loop marked aborted (``Capture.recovered`` is True).
    """
    path = Path(path)
    if path.is_dir():
        raise CaptureFileError(f"{path} is a folder, not a capture file",
                               hint=f"pass the capture files in it, e.g. {path}/*.mcap")
    if not path.is_file():
        raise CaptureFileError(f"{path}: no such capture file", hint="check the path")
    with open(path, "rb") as f:
        return _decode(f, path, path.stat().st_size, recover)


def decode(data: bytes, name: str | Path, *, recover: bool = False) -> Capture:
    """A capture file's bytes (an upload, before it is stored) decoded as :func:`read` decodes
    the file; ``name`` stands for the file in errors and in ``Capture.path``."""
    return _decode(io.BytesIO(data), Path(name), len(data), recover)


def _decode(f, path: Path, size: int, recover: bool) -> Capture:
    """The one decoder of a capture (every full read goes through here, once per file)."""
    meta: CaptureMeta | None = None
    end: CaptureEnd | None = None
    series: dict[str, _Blocks] = {}
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    footer = False
    problem = ""
    reader = StreamReader(f, validate_crcs=True, record_size_limit=_RECORD_LIMIT)
    try:
        for rec in reader.records:
            if isinstance(rec, Header):
                if rec.profile != PROFILE:
                    raise CaptureFileError(
                        f"{path}: an MCAP file but not a Machine Dr. capture "
                        f"(profile {rec.profile!r}, library {rec.library!r})",
                        hint="give a file written by `machdr-agent capture`")
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                meta, end = _message(path, rec, channels, schemas, meta, end, series)
            elif isinstance(rec, Footer):
                footer = True
    except CaptureFileError:
        raise
    except MessageError as exc:
        raise CaptureFileError(f"{path}: {exc}") from None
    except Exception as exc:  # the mcap reader raises many types on damaged input
        if meta is None and (size < 8 or isinstance(exc, InvalidMagic)):
            raise CaptureFileError(f"{path}: not an MCAP file ({_why(exc)})",
                                   hint="give a file written by `machdr-agent capture`") from None
        problem = f"truncated or corrupt near byte {f.tell()} of {size} ({_why(exc)})"
    if meta is None:
        raise CaptureFileError(f"{path}: not a Machine Dr. capture: no capture metadata"
                               + (f"; {problem}" if problem else ""),
                               hint="give a file written by `machdr-agent capture`")
    if not recover:
        if problem:
            raise CaptureFileError(f"{path}: {problem}", hint=_RECOVER_HINT)
        if not footer or end is None:
            raise CaptureFileError(f"{path}: incomplete capture: no end record "
                                   "(was the write interrupted?)", hint=_RECOVER_HINT)
    return _assemble(path, meta, end, series, strict=not recover,
                     why=problem or ("" if footer and end else "no end record"))


_RECOVER_HINT = ("re-record the capture, or read what was recorded with "
                 "`machdr-agent inspect --recover FILE`")


def _flat_meta(meta: CaptureMeta) -> dict[str, str]:
    """The metadata record: the facts a generic MCAP tool shows, as flat strings, and the whole
    CaptureMeta as JSON (MCAP metadata values are strings)."""
    flat = {"schema_version": str(meta.schema_version), "capture_id": meta.capture_id,
            "machine_id": meta.machine_id, "machine_name": meta.machine_name, "axis": meta.axis,
            "axis_kind": meta.axis_kind, "loops": ",".join(meta.loops), "driver": meta.driver,
            "sample_rate_hz": repr(float(meta.sample_rate_hz)),
            "kpp": repr(float(meta.gains.kpp)), "kvp": repr(float(meta.gains.kvp)),
            "kvi": repr(float(meta.gains.kvi)), "software_version": meta.software_version,
            "created_utc": meta.created_utc}
    for loop, ex in meta.excitation.items():
        flat[f"excitation.{loop}"] = ex.model_dump_json()
    return {**flat, "meta_json": meta.model_dump_json()}


def _why(exc: Exception) -> str:
    return f"{type(exc).__name__}: {exc}".strip().rstrip(":")[:160]


def _message(path, rec, channels, schemas, meta, end, series):
    ch = channels.get(rec.channel_id)
    if ch is None:
        raise CaptureFileError(f"{path}: message on unknown channel {rec.channel_id}",
                               hint=_RECOVER_HINT)
    sch = schemas.get(ch.schema_id)
    name = sch.name if sch else ""
    if ch.topic == META_TOPIC:
        if name != CaptureMeta.NAME or meta is not None:
            raise CaptureFileError(f"{path}: unexpected or repeated capture metadata")
        return CaptureMeta.from_bytes(rec.data, f"{path} {META_TOPIC}"), end
    if meta is None:
        raise CaptureFileError(f"{path}: not a Machine Dr. capture: data before metadata",
                               hint="give a file written by `machdr-agent capture`")
    if ch.topic == END_TOPIC and name == CaptureEnd.NAME:
        return meta, CaptureEnd.from_bytes(rec.data, f"{path} {END_TOPIC}")
    m = _SERIES.match(ch.topic)
    if m and name == SeriesBlock.NAME:
        blk = SeriesBlock.from_bytes(rec.data, f"{path} {ch.topic}")
        b = series.setdefault(m[2], _Blocks())
        if not b.broken:
            want_seq = len(b.blocks)
            want_start = b.n
            lens = {len(getattr(blk, s)) for s in SIGNALS}
            if blk.seq != want_seq or blk.start != want_start:
                b.broken = f"block {blk.seq} starts at {blk.start}, expected {want_seq}/{want_start}"
            elif (len(lens) != 1 or blk.sample_rate_hz != meta.sample_rate_hz
                  or ("velocity" if m[2] == STEADY else m[2]) != blk.loop):
                b.broken = f"block {blk.seq} is inconsistent (lengths/rate/loop)"
            else:
                b.blocks.append(blk)
                b.n += len(blk.command)
    return meta, end


def _assemble(path: Path, meta: CaptureMeta, end: CaptureEnd | None, series: dict[str, _Blocks],
              strict: bool, why: str) -> Capture:
    recordings: dict[str, Recording] = {}
    for loop, b in series.items():
        if b.broken and strict:
            raise CaptureFileError(f"{path}: loop {loop}: {b.broken}", hint=_RECOVER_HINT)
        arrays = {s: np.concatenate([np.asarray(getattr(blk, s), dtype=float) for blk in b.blocks])
                  if b.blocks else np.zeros(0) for s in SIGNALS}
        le = (end.steady if loop == STEADY else end.loops.get(loop)) if end else None
        ok = le is not None and le.n_samples == arrays["command"].size and le.digest == digest(arrays)
        if strict and not ok:
            raise CaptureFileError(f"{path}: loop {loop}: samples do not match the end record "
                                   "(count or sha256 digest)", hint=_RECOVER_HINT)
        if ok:
            aborted, reason = le.aborted, le.reason
        else:
            aborted, reason = True, f"recovered {arrays['command'].size} samples from an " \
                                    f"incomplete file ({b.broken or why})"
        recordings[loop] = Recording(
            axis=meta.axis, loop="velocity" if loop == STEADY else loop,
            sample_rate_hz=meta.sample_rate_hz, aborted=aborted,
            reason=reason, extra={"capture_id": meta.capture_id,
                                  "t0_ns": b.blocks[0].t0_ns if b.blocks else 0}, **arrays)
    if strict and end is not None:
        missing = set(end.loops) - set(recordings)
        if any(end.loops[lp].n_samples for lp in missing):
            raise CaptureFileError(f"{path}: loops {sorted(missing)} are in the end record but "
                                   "have no samples", hint=_RECOVER_HINT)
    recovered = not strict and (end is None or any(r.aborted and r.reason.startswith("recovered")
                                                   for r in recordings.values()) or bool(why))
    steady = recordings.pop(STEADY, None)
    if strict and end is not None and end.steady is not None and end.steady.n_samples and steady is None:
        raise CaptureFileError(f"{path}: the constant-speed run is in the end record but has no "
                               "samples", hint=_RECOVER_HINT)
    if recovered and not recordings:
        raise CaptureFileError(f"{path}: nothing recoverable ({why})", hint="re-record the capture")
    if end is not None and not recovered:
        meta = meta.model_copy(update={"aborted": end.aborted, "reason": end.reason})
    else:
        meta = meta.model_copy(update={"aborted": True, "reason": f"incomplete file ({why})"})
    return Capture(meta=meta, recordings=recordings, end=end, path=path, recovered=recovered,
                   steady=steady)


def read_meta(path: str | Path) -> CaptureMeta:
    """Only the capture metadata (first message), without reading the series."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            channels: dict[int, Channel] = {}
            for rec in StreamReader(f, validate_crcs=True, record_size_limit=_RECORD_LIMIT).records:
                if isinstance(rec, Header) and rec.profile != PROFILE:
                    break
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is not None and ch.topic == META_TOPIC:
                        return CaptureMeta.from_bytes(rec.data, f"{path} {META_TOPIC}")
                    break
    except MessageError as exc:
        raise CaptureFileError(str(exc)) from None
    except Exception as exc:
        raise CaptureFileError(f"{path}: cannot read capture metadata ({_why(exc)})") from None
    raise CaptureFileError(f"{path}: not a Machine Dr. capture: no capture metadata",
                           hint="give a file written by `machdr-agent capture`")


SAME_POSITION = {"linear": 0.1e-3, "rotary": math.radians(0.1)}   # m, rad: one position


def same_place(a: "Capture", b: "Capture") -> bool:
    """Whether two captures of one axis were taken at one place: start positions within
    :data:`SAME_POSITION` of each other, and the same stated payload."""
    return (abs(a.meta.start_position - b.meta.start_position) <= SAME_POSITION[a.meta.axis_kind]
            and abs((a.meta.payload_kg or 0.0) - (b.meta.payload_kg or 0.0)) < 1e-9)
