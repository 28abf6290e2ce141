"""Bad capture files refused: corrupt, truncated and foreign MCAP files give one CaptureFileError
line (never another exception type, never wrong data), and captures whose signals are NaN, inf,
clipped, saturated, constant, too short or without coherence never yield a model.

The garbage is made from a real simulator recording (the simulated TNC640 excites Y, both loops),
damaged byte by byte or signal by signal and written with the real ``CaptureWriter``. The
undamaged recording identifies (positive control), so each refusal is the damage's doing.
"""

from __future__ import annotations

import json
import random
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import Writer

from machdr.agent import capture as cap
from machdr.agent import config as agent_config
from machdr.cloud import engine
from machdr.cloud import identify as idf
from machdr.shared import capturefile, machine
from machdr.shared.errors import CaptureFileError
from machdr.shared.messages import SIGNALS

pytestmark = pytest.mark.slow

M = machine.load("mcu5x")
AXIS = "Y"


@pytest.fixture(scope="module")
def real(tmp_path_factory) -> capturefile.Capture:
    """One real capture of Y (velocity and position loops, 3 s each) on the simulated TNC640."""
    from machdr.simulator.tnc640 import SimulatedTNC640
    out = tmp_path_factory.mktemp("real")
    drv = SimulatedTNC640(M, realism=True, seed=3)
    plan = cap.plan_capture(M, AXIS, ["velocity", "position"], agent_config.default(),
                            drv.read_gains(AXIS), drv.read_state(AXIS).position, duration_s=3.0,
                            machine_id=M.id)
    plan.check()
    res = cap.run(drv, plan, out)
    assert not res.aborted, res.reason
    return capturefile.read(res.path)


def one_line(exc: Exception) -> str:
    line = exc.oneline()
    assert "\n" not in line and 0 < len(line) < 600, line
    return line


# --- corrupt, truncated, foreign files -----------------------------------------------------------

def test_the_undamaged_capture_reads_and_identifies(real):
    models = engine.identify_captures(M, [real])
    assert [m.axis for m in models] == [AXIS]
    assert models[0].params["jm"] == pytest.approx(M.axes[AXIS].plant.jm, rel=0.1)


def test_every_truncation_is_refused_in_one_line(real, tmp_path):
    data = real.path.read_bytes()
    rng = random.Random(1)
    cuts = sorted({0, 1, 7, 8, 9, len(data) - 1, len(data) - 8, len(data) - 9}
                  | {rng.randrange(len(data)) for _ in range(24)})
    seen = set()
    for cut in cuts:
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        with pytest.raises(CaptureFileError) as ei:
            capturefile.read(p)
        seen.add(one_line(ei.value).split(": ", 1)[1][:30])
    print(len(cuts), "cuts;", sorted(seen)[:6])


def test_bit_flips_are_refused_or_harmless(real, tmp_path):
    """A flipped byte anywhere: CaptureFileError, or (a byte outside every CRC and digest, e.g.
    in the summary index) the very same data; never a different recording."""
    data = bytearray(real.path.read_bytes())
    rng = random.Random(2)
    refused = harmless = 0
    for i in range(40):
        pos = rng.randrange(len(data))
        bad = bytearray(data)
        bad[pos] ^= 1 << rng.randrange(8)
        p = tmp_path / f"flip{i}.mcap"
        p.write_bytes(bad)
        try:
            got = capturefile.read(p)
        except CaptureFileError as exc:
            one_line(exc)
            refused += 1
            continue
        harmless += 1
        assert got.meta.model_dump(exclude={"aborted", "reason"}) == \
            real.meta.model_dump(exclude={"aborted", "reason"}), pos
        for loop, rec in real.recordings.items():
            for s in SIGNALS:
                np.testing.assert_array_equal(getattr(got.recordings[loop], s), getattr(rec, s))
    print(f"bit flips: {refused} refused, {harmless} harmless")
    assert refused + harmless == 40 and refused >= 30


def _foreign_mcap(path: Path, profile: str, meta: bool = False) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile=profile, library="someone else")
        sid = w.register_schema(name="std_msgs/String", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/capture/meta" if meta else "/chatter",
                                 message_encoding="json", schema_id=sid)
        w.add_message(cid, log_time=1, publish_time=1, data=json.dumps({"data": "hi"}).encode())
        w.finish()
    return path


@pytest.mark.parametrize("name,make", [
    ("empty", lambda p: p.write_bytes(b"")),
    ("random bytes", lambda p: p.write_bytes(random.Random(3).randbytes(50_000))),
    ("json", lambda p: p.write_text(json.dumps({"capture_id": "x"}))),
    ("png header", lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 100)),
    ("mcap magic only", lambda p: p.write_bytes(b"\x89MCAP0\r\n")),
    ("ros2 mcap", lambda p: _foreign_mcap(p, "ros2")),
    ("mcap, our topic, no profile", lambda p: _foreign_mcap(p, "", meta=True)),
    ("our profile, foreign messages", lambda p: _foreign_mcap(p, capturefile.PROFILE, meta=True)),
    ("our profile, no meta", lambda p: _foreign_mcap(p, capturefile.PROFILE)),
    ("a folder", lambda p: p.mkdir()),
])
def test_foreign_files_are_refused_in_one_line(name, make, tmp_path):
    p = tmp_path / "x.mcap"
    make(p)
    with pytest.raises(CaptureFileError) as ei:
        capturefile.read(p)
    line = one_line(ei.value)
    assert str(p) in line
    with pytest.raises(CaptureFileError):
        capturefile.read_meta(p)


def test_an_interrupted_file_is_refused_strictly_and_recovered_marked_aborted(real, tmp_path):
    w = capturefile.CaptureWriter(tmp_path / "int.mcap",
                                  real.meta.model_copy(update={"capture_id": "int0001"}))
    rec = real.recordings["velocity"]
    for a in range(0, 5000, 1000):
        w.add_block(_slice(rec, a, a + 1000))
    w.close_incomplete()
    with pytest.raises(CaptureFileError, match="no end record|truncated") as ei:
        capturefile.read(w.part)
    one_line(ei.value)
    got = capturefile.read(w.part, recover=True)
    assert got.recovered and got.recordings["velocity"].aborted
    refused: list = []
    assert engine.identify_captures(M, [got], refused=refused) == []
    assert "aborted" in one_line(refused[0][1])


# --- garbage signals -----------------------------------------------------------------------------

def _slice(rec, a, b):
    return replace(rec, **{s: getattr(rec, s)[a:b] for s in SIGNALS})


def _write(real, tmp_path: Path, name: str, damage) -> capturefile.Capture:
    """The real capture with each loop's signals passed through ``damage(loop, arrays)``."""
    meta = real.meta.model_copy(update={"capture_id": f"bad-{name}"[:100]})
    w = capturefile.CaptureWriter(tmp_path / f"{name}.mcap", meta)
    for loop, rec in real.recordings.items():
        arrays = {s: np.array(getattr(rec, s), dtype=float) for s in SIGNALS}
        damage(loop, arrays)
        bad = replace(rec, **arrays)
        n = bad.command.size
        for a in range(0, max(n, 1), 1000):
            w.add_block(_slice(bad, a, a + 1000))
        w.end_loop(loop, False)
    w.finish(False)
    return capturefile.read(w.path)


def _out(loop):
    return "speed_rad_s" if loop == "velocity" else "position"


def _nan_at(name, frac=0.001, value=np.nan):
    def f(loop, a):
        x = a[name if name != "out" else _out(loop)]
        idx = np.random.default_rng(0).choice(x.size, max(1, int(frac * x.size)), replace=False)
        x[idx] = value
    return f


def _clip(name, level=0.6):
    def f(loop, a):
        x = a[name if name != "out" else _out(loop)]
        c = x.mean()
        r = level * (x.max() - x.min()) / 2
        np.clip(x, c - r, c + r, out=x)
    return f


def _noise(loop, a):
    rng = np.random.default_rng(4)
    o = a[_out(loop)]
    a[_out(loop)] = rng.standard_normal(o.size) * o.std()


def _shuffle(loop, a):
    o = a[_out(loop)]
    np.random.default_rng(5).shuffle(o)


def _constant(loop, a):
    a[_out(loop)][:] = 1e-3


def _saturate(loop, a):
    lim = M.axes[AXIS].current_limit_a
    a["current_a"][::50] = lim


def _short(loop, a):
    for s in SIGNALS:
        a[s] = a[s][:800]


GARBAGE = {
    "one NaN in the command": _nan_at("command", 0.0),
    "NaN in the response": _nan_at("out", 0.001),
    "inf in the response": _nan_at("out", 0.001, np.inf),
    "-inf in the current": _nan_at("current_a", 0.001, -np.inf),
    "NaN everywhere": lambda loop, a: [a[s].__setitem__(slice(None), np.nan) for s in SIGNALS],
    "clipped response": _clip("out"),
    "clipped command": _clip("command"),
    "current at its limit": _saturate,
    "constant response": _constant,
    "noise, no coherence": _noise,
    "shuffled response": _shuffle,
    "800 samples": _short,
}


@pytest.mark.parametrize("name", list(GARBAGE))
def test_garbage_signals_never_yield_a_model(name, real, tmp_path):
    bad = _write(real, tmp_path, name.replace(" ", "_").replace(",", ""), GARBAGE[name])
    refused: list = []
    assert engine.identify_captures(M, [bad], refused=refused) == []
    (axis, exc), = refused
    assert axis == AXIS and isinstance(exc, idf.IdentificationRefused)
    print(f"{name}: {one_line(exc)}")
    with pytest.raises(idf.IdentificationRefused):
        engine.identify_captures(M, [bad])


@settings(max_examples=4, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), mix=st.floats(0.9, 1.0), loop=st.sampled_from(["velocity", "position"]))
def test_mostly_noise_never_yields_a_model(seed, mix, loop, real, tmp_path_factory):
    """Property: replacing >= 90 % of one loop's response by noise of the same power (seeded)
    leaves too little coherence for any model; identification refuses, it never fits noise."""
    def damage(lp, a):
        if lp == loop:
            o = a[_out(lp)]
            noise = np.random.default_rng(seed).standard_normal(o.size) * o.std()
            a[_out(lp)] = (1 - mix) * o + mix * noise
    bad = _write(real, tmp_path_factory.mktemp("noise"), f"noise{seed}", damage)
    refused: list = []
    assert engine.identify_captures(M, [bad], refused=refused) == [], (seed, mix, loop)
    assert refused and isinstance(refused[0][1], idf.IdentificationRefused)
