"""The agent's first look at a recommendation payload: the refusal names what was wrong (no JSON,
not an envelope, not a valid envelope, the other kind), before anything parses the payload."""

from __future__ import annotations

import asyncio
import json
from types import SimpleNamespace

import pytest

from machdr.agent import config
from machdr.agent.recommendations import Recommendations
from machdr.shared import signing

KEY = "machdr/mcu5x/recommendation/XY"


@pytest.fixture
def recs(tmp_path):
    key = signing.generate_key()
    signing.save_public_key(key, tmp_path / "cloud.pub")
    cfg = config.parse({"security": {"public_keys": ["cloud.pub"], "require_signature": True},
                        "daemon": {"state_dir": "state"}}, base_dir=str(tmp_path))
    (tmp_path / "state").mkdir()
    recorded: list[dict] = []
    agent = SimpleNamespace(cfg=cfg, state_dir=tmp_path / "state", machine_id="mcu5x",
                            record=lambda action, **kw: recorded.append({"action": action, **kw}))
    r = Recommendations(agent, presence=None)
    return r, key, recorded


def refusal(r: Recommendations, recorded: list, data: bytes) -> str:
    out = asyncio.run(r.handle(data, KEY))
    assert out["status"] == "refused"
    assert recorded[-1]["action"] == "refused"
    return recorded[-1]["reason"]


def payload(seq: int = 1) -> bytes:
    return json.dumps({"machine_id": "mcu5x", "seq": seq, "axes": []}).encode()


def test_garbage_is_malformed_not_unsigned(recs):
    r, _, recorded = recs
    why = refusal(r, recorded, b"\x00\xffgarbage")
    assert why.startswith(f"signature check failed on {KEY}: malformed: the recommendation "
                          "payload is not JSON (9 bytes)")
    assert "unsigned" not in why and "[signing] private_key" not in why
    assert "malformed: the recommendation payload is JSON but not an object" in refusal(r, recorded, b"[1, 2]")
    assert "nested too deeply" in refusal(r, recorded, b"[" * 5000 + b"]" * 5000)


def test_a_json_object_without_a_signature_is_unsigned(recs):
    r, _, recorded = recs
    why = refusal(r, recorded, payload())
    assert ": unsigned: unsigned recommendation refused (hint: the cloud needs [signing] private_key)" in why


def test_envelopes_that_are_not_valid_or_the_wrong_kind(recs):
    r, key, recorded = recs
    kid = signing.key_id(key.public_key())
    good = json.loads(signing.sign(payload(), key, kid, 60, epoch=5))
    v1 = {k: v for k, v in good.items() if k not in ("kind", "epoch")} | {"schema_version": 1}
    assert ": malformed: not a valid machdr.SignedEnvelope: schema_version" in \
        refusal(r, recorded, json.dumps(v1).encode())
    cap = signing.sign(json.dumps({"machine_id": "mcu5x"}).encode(), key, kid, 60, kind="capture")
    assert ": wrong_kind: a capture envelope, expected a recommendation" in refusal(r, recorded, cap)
    # none of this was recorded by the verifier: the genuine envelope still passes
    assert r._unwrap(json.dumps(good).encode()) == payload()
    assert r.verifier.last_epoch("mcu5x") == 5
