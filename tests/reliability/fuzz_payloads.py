"""Generators of malformed payloads for the fuzz tests (seeded, deterministic, no Zenoh here).

Each wire model gets a *valid* document builder and :func:`corpus` derives malformed variants of
it, one of the kinds in :data:`KINDS`. Every variant is invalid **by construction** for the model
it targets (``test_fuzz_cloud.test_corpus_is_really_malformed`` checks that with the model's own
``from_bytes``), so a handler that accepts one has a bug, and the count of refusals a handler logs
must equal the count sent.

Kinds that the schema *accepts* although they are nonsense (another machine's id in the payload,
NaN in an unconstrained float) are not in the corpus: they are built by :func:`semantic` and
tested one by one, since refusing them is the handler's job, not the schema's.
"""

from __future__ import annotations

import copy
import functools
import datetime as dt
import hashlib
import json
import random
from typing import Callable

from machdr.shared import machine as machines
from machdr.shared.messages import CaptureMeta, Excitation
from machdr.shared.recommendation import (AgentStatus, AuditReport, AxisModel, AxisRecommendation,
                                          LoopPrediction, MonitorBlock, Recommendation)

KINDS = ("random_bytes", "empty", "truncated", "bad_utf8", "json_scalar", "wrong_type",
         "missing_field", "extra_field", "huge_value", "nan_inf", "wrong_model", "deep_nesting",
         "oversized", "bad_version")
# Relative weights: oversized payloads are MBs each, so they are a small share of a batch.
WEIGHTS = {k: 10 for k in KINDS} | {"oversized": 0.15, "deep_nesting": 4}

MCU = machines.load("mcu5x")
SHA0 = "0" * 64
GAINS = {"kpp": 32.0, "kvp": 10.0, "kvi": 1000.0}


# --- valid documents ---------------------------------------------------------------------------

def status_doc(machine_id: str = "m1") -> dict:
    return AgentStatus(machine_id=machine_id, machine_name="fuzz", driver="sim", policy="manual",
                       at=1.7e9, gains={"Y": GAINS}).model_dump(mode="json")


def audit_doc(machine_id: str = "m1", change_id: str = "c0001") -> dict:
    return AuditReport(change_id=change_id, machine_id=machine_id, at=1.7e9, axis="Y",
                       action="refused", rec_id="r1", before=GAINS, after=GAINS,
                       reason="fuzz").model_dump(mode="json")


def monitor_doc(machine_id: str = "m1", axis: str = "Y", n: int = 10) -> dict:
    return MonitorBlock(machine_id=machine_id, axis=axis, seq=1, t0_s=1.7e9, rate_hz=100.0,
                        position=[0.0] * n, following_error=[1e-6] * n, current_a=[0.1] * n,
                        speed_rad_s=[0.0] * n, gains=GAINS, state="idle").model_dump(mode="json")


def meta_doc(machine_id: str = "m1", axis: str = "Y", capture_id: str = "cap0001") -> dict:
    exc = {lp: Excitation(loop=lp, f0_hz=1, f1_hz=200, duration_s=2.5, amplitude=1.0,
                          amplitude_unit="rad/s", fade_s=0.1, periods=1) for lp in ("velocity",)}
    return CaptureMeta(capture_id=capture_id, machine_id=machine_id, axis=axis, axis_kind="linear",
                       loops=["velocity"], gains=GAINS, driver="sim", sample_rate_hz=1000.0,
                       block_size=1000, excitation=exc, software_version="fuzz",
                       created_utc="2026-12-13T00:00:00Z").model_dump(mode="json")


def manifest_doc(machine_id: str = "m1", axis: str = "Y", capture_id: str = "cap0001") -> dict:
    return {"schema_version": 1, "capture_id": capture_id, "machine_id": machine_id, "axis": axis,
            "loops": ["velocity"], "filename": f"{capture_id}.mcap", "size_bytes": 10,
            "sha256": SHA0, "chunk_size": 4096, "n_chunks": 1, "aborted": False,
            "meta": meta_doc(machine_id, axis, capture_id)}


def chunk_doc(capture_id: str = "cap0001", data: bytes = b"x", index: int = 0) -> dict:
    return {"schema_version": 1, "capture_id": capture_id, "sha256": SHA0, "index": index,
            "n_chunks": 1, "offset": 0, "chunk_sha256": hashlib.sha256(data).hexdigest()}


def recommendation_doc(seq: int = 1, machine_id: str = "mcu5x", factor: float = 1.05,
                       axes: tuple[str, ...] = ("X",)) -> dict:
    """A recommendation for the built-in mcu5x that the agent's checks accept (kpp x 1.05 on X;
    Y's file gains already exceed its 0 dB velocity peak limit, so Y is refused as it is)."""
    out = []
    for a in axes:
        ax = MCU.axes[a]
        g = ax.gains
        after = {"kpp": g.kpp * factor, "kvp": g.kvp, "kvi": g.kvi}
        out.append(AxisRecommendation(
            axis=a, before=g, after=after, model=AxisModel.from_axis(a, ax),
            predicted={"velocity": LoopPrediction(), "position": LoopPrediction()}))
    return Recommendation(rec_id=f"rec{seq:06d}", machine_id=machine_id, seq=seq,
                          created_utc=dt.datetime.now(dt.timezone.utc).isoformat(),
                          axes=out).model_dump(mode="json")


DOCS: dict[str, Callable[[], dict]] = {
    "machdr.AgentStatus": status_doc, "machdr.AuditReport": audit_doc,
    "machdr.MonitorBlock": monitor_doc, "machdr.CaptureManifest": manifest_doc,
    "machdr.CaptureChunk": chunk_doc, "machdr.Recommendation": recommendation_doc,
}


# --- walking a document --------------------------------------------------------------------------

# Paths whose value is a free-form JSON object (any content is valid there): never mutated into,
# and never the place an "extra field" goes.
FREE = {"before", "after", "units"}
# Keys that are optional (have defaults): deleting them is not an error.
OPTIONAL = {"schema_version", "machine_name", "reason", "method", "groups", "binding", "infeasible",
            "pending", "spooled", "last_capture", "last_recommendation", "last_applied", "axis",
            "rec_id", "before", "after", "predicted", "start_position", "units", "host", "aborted",
            "amplitude_source", "stored_as", "mt", "ct", "k", "source", "gm_db", "pm_deg",
            "peak_db", "bw_hz", "stable", "f1_hz", "amplitude", "periods", "fade_s", "activity",
            "stderr"}
# Dict-valued fields whose keys are data (``gains`` per axis, ``excitation`` per loop): adding a
# key there is not an "extra field" and deleting one is not a missing field.
MAPS = {"gains", "excitation", "predicted", "loops", "stderr"}
# Free-form strings (any value of the right type is valid): no constraint to break with length.
# Ident-typed fields (pattern + max 128 chars) are the ones a huge string must be refused in.
IDENTS = {"machine_id", "capture_id", "change_id", "rec_id"}
NOT_IDENT_IN = {"AuditReport": {"rec_id"}}   # AuditReport.rec_id is a plain str | None
# Floats that must be finite and positive: NaN/inf there must be refused by the schema.
FINITE = {"kpp", "kvp", "kvi", "jm", "bm", "kt", "r_m_rad", "current_loop_hz", "delay_s"}
POSITIVE = {"rate_hz", "sample_rate_hz", "f0_hz", "duration_s"}


def _paths(doc, prefix=()):
    """(path, value) of every node below the top, skipping free-form objects."""
    if prefix and prefix[-1] in FREE:
        return
    if isinstance(doc, dict):
        for k, v in doc.items():
            p = prefix + (k,)
            yield p, v
            yield from _paths(v, p)
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:3]):
            p = prefix + (i,)
            yield p, v
            yield from _paths(v, p)


def _set(doc, path, value):
    d = doc
    for p in path[:-1]:
        d = d[p]
    d[path[-1]] = value


def _del(doc, path):
    d = doc
    for p in path[:-1]:
        d = d[p]
    del d[path[-1]]


def _in_map(path) -> bool:
    """The last step of ``path`` is a data key of a map (``gains.Y``), not a model field."""
    return len(path) >= 2 and path[-2] in MAPS


def _model_dicts(doc, prefix=()):
    """Paths of the dicts that are pydantic models (extra keys forbidden)."""
    if prefix and prefix[-1] in FREE:
        return
    if isinstance(doc, dict):
        if not (prefix and prefix[-1] in MAPS):
            yield prefix
        for k, v in doc.items():
            yield from _model_dicts(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:2]):
            yield from _model_dicts(v, prefix + (i,))


def _wrong(value, rng: random.Random):
    """A value of a type the field cannot take (pydantic lax mode included)."""
    if isinstance(value, bool):
        return rng.choice(["maybe", [], {"x": 1}, 2.5])
    if isinstance(value, (int, float)):
        return rng.choice(["not a number", [], {"x": 1}, [1.0]])
    if isinstance(value, str):
        return rng.choice([[], {"x": 1}, 17, 3.5, True])
    if isinstance(value, list):
        return rng.choice(["list", 5, {"x": 1}, True])
    if isinstance(value, dict):
        return rng.choice(["dict", 5, [1, 2], True])
    return {"x": [1]}


@functools.lru_cache(maxsize=None)
def _valid_bytes(model: str) -> bytes:
    return json.dumps(DOCS[model]()).encode()


def _name(model: str) -> str:
    return model.split(".", 1)[1]


# --- malformed variants --------------------------------------------------------------------------

def malformed(model: str, rng: random.Random, kind: str, doc: dict | None = None) -> bytes:
    """One payload of ``kind`` that ``model`` (a wire name, e.g. machdr.AgentStatus) must refuse."""
    doc = copy.deepcopy(doc if doc is not None else DOCS[model]())
    raw = json.dumps(doc).encode()
    short = _name(model)
    if kind == "random_bytes":
        b = rng.randbytes(rng.randint(1, 2048))
        return b if not b.lstrip().startswith((b"{", b"[")) else b"\x00" + b
    if kind == "empty":
        return rng.choice([b"", b" ", b"\n", b"\t\r\n"])
    if kind == "truncated":
        return raw[:rng.randrange(0, len(raw) - 1)]
    if kind == "bad_utf8":
        i = raw.index(b'"', rng.randrange(0, len(raw) // 2)) + 1
        return raw[:i] + rng.choice([b"\xff", b"\xc3\x28", b"\xed\xa0\x80", b"\xf8\x88"]) + raw[i:]
    if kind == "json_scalar":
        return rng.choice([b"null", b"true", b"0", b"-1", b'"text"', b"[]", b"[{}]", b"1e999",
                           b"NaN", b"{}", json.dumps([doc]).encode()])
    if kind == "wrong_type":
        paths = [(p, v) for p, v in _paths(doc) if not _in_map(p) or isinstance(v, dict)]
        p, v = rng.choice(paths)
        if p[-1] in ("before", "after"):        # free-form dict | None: a list is still wrong
            _set(doc, p, rng.choice([[1], "x", 5]))
        else:
            _set(doc, p, _wrong(v, rng))
        return json.dumps(doc).encode()
    if kind == "missing_field":
        paths = [p for p, _ in _paths(doc) if isinstance(p[-1], str) and p[-1] not in OPTIONAL
                 and not _in_map(p)]
        _del(doc, rng.choice(paths))
        return json.dumps(doc).encode()
    if kind == "extra_field":
        where = rng.choice(list(_model_dicts(doc)))
        key = rng.choice(["extra", "machine", "gain", "__proto__", "schema", "x" * 40, "Kpp"])
        d = doc
        for p in where:
            d = d[p]
        d[key] = rng.choice([1, "x", None, [], {}])
        return json.dumps(doc).encode()
    if kind == "huge_value":
        choice = rng.randrange(3)
        idents = [p for p, v in _paths(doc) if p[-1] in IDENTS and isinstance(v, str)
                  and p[-1] not in NOT_IDENT_IN.get(short, ())]
        if choice == 0 and idents:   # longer than an Ident's 128 characters
            _set(doc, rng.choice(idents), "a" * rng.choice([129, 1000, 65536]))
        elif choice == 1:            # a version no reader knows
            doc["schema_version"] = rng.choice([2, 10**6, 10**30, -(10**30)])
        else:                        # integers that are not integers any more, or negative counts
            ints = [p for p, v in _paths(doc) if type(v) is int and p[-1] != "schema_version"
                    and p[-1] in ("seq", "size_bytes", "chunk_size", "n_chunks", "index", "offset",
                                  "block_size", "periods")]
            if ints:
                _set(doc, rng.choice(ints), rng.choice([-(10**30), -1, 1e300, 10**30 + 0.5]))
            else:
                _set(doc, ("schema_version",), 10**30)
        return json.dumps(doc).encode()
    if kind == "nan_inf":
        fin = [p for p, v in _paths(doc) if isinstance(v, float) and p[-1] in FINITE]
        pos = [p for p, v in _paths(doc) if isinstance(v, (int, float)) and p[-1] in POSITIVE]
        lit = rng.choice(["NaN", "Infinity", "-Infinity", '"NaN"', '"-Infinity"', "1e999"])
        if fin and (not pos or rng.random() < 0.7):
            _set(doc, rng.choice(fin), "@@")
        elif pos:
            _set(doc, rng.choice(pos), "@@")
            lit = rng.choice(["NaN", "-Infinity", '"NaN"', "-1e999"])   # +inf > 0 is allowed
        else:
            doc["schema_version"] = "@@"
        return json.dumps(doc).replace('"@@"', lit).encode()
    if kind == "wrong_model":
        other = rng.choice([m for m in DOCS if m != model])
        return _valid_bytes(other)
    if kind == "deep_nesting":
        depth = rng.choice([300, 1000, 10_000, 50_000])
        opener, closer = rng.choice([("[", "]"), ('{"a":', "}")])
        nest = opener * depth + "1" + closer * depth
        if rng.random() < 0.5:
            return nest.encode()
        key = rng.choice([p for p, _ in _paths(doc) if len(p) == 1])
        doc[key[0]] = "@@"
        return json.dumps(doc).replace('"@@"', nest).encode()
    if kind == "oversized":
        size = rng.choice([1 << 20, 2 << 20, 4 << 20])
        if rng.random() < 0.5:
            return b"[" + b"1," * (size // 2) + b"1]"
        idents = [p for p, v in _paths(doc) if p[-1] in IDENTS and isinstance(v, str)
                  and p[-1] not in NOT_IDENT_IN.get(short, ())]
        if idents:
            _set(doc, rng.choice(idents), "m" * size)
        else:
            doc["padding"] = "p" * size
        return json.dumps(doc).encode()
    if kind == "bad_version":
        doc["schema_version"] = rng.choice([0, 2, "1", None, "v1"])
        return json.dumps(doc).encode()
    raise ValueError(f"unknown kind {kind!r}")


def corpus(model: str, n: int, seed: int, doc_factory: Callable[[], dict] | None = None,
           kinds=KINDS) -> list[tuple[str, bytes]]:
    """``n`` (kind, payload) pairs, every kind present, reproducible from ``seed``."""
    rng = random.Random(seed)
    ks = list(kinds)
    weights = [WEIGHTS[k] for k in ks]
    base = (doc_factory or DOCS[model])()
    picks = ks + rng.choices(ks, weights, k=max(0, n - len(ks)))
    return [(k, malformed(model, rng, k, base)) for k in picks[:n]]


# --- schema-valid nonsense (the handler must refuse it) ---------------------------------------

def semantic(model: str, key_machine: str = "m1") -> dict[str, bytes]:
    """Payloads the schema accepts but a receiver must not: name → payload."""
    doc = DOCS[model]()
    out = {}
    if "machine_id" in doc:
        other = dict(doc, machine_id="m2" if key_machine != "m2" else "m3")
        out["other_machine"] = json.dumps(other).encode()
    for field in ("at", "t0_s"):
        if field in doc:
            out[f"nan_{field}"] = json.dumps(dict(doc, **{field: "NaN"})).encode()
    if model == "machdr.MonitorBlock":
        out["nan_signal"] = json.dumps(dict(doc, following_error=["NaN"] * len(doc["position"]))).encode()
    return out
