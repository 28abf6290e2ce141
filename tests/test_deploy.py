"""The deploy files are valid: systemd units verify, example configs load, Zenoh configs open."""

import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from machdr.agent import config as agent_config
from machdr.agent.daemon import build as agent_build
from machdr.cloud import config as cloud_config
from machdr.cloud.service import build as cloud_build
from machdr.shared import zconf
from machdr.shared.errors import ConfigError

from tests.pki import deploy_copy, make_fleet, needs_openssl
from tests.testkit import free_port, wait_for

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"


@pytest.mark.parametrize("unit", ["machdr-agent.service", "machdr-cloud.service"])
def test_systemd_units_verify(unit, tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed on this machine")
    text = (DEPLOY / "systemd" / unit).read_text()
    assert "Restart=on-failure" in text and "User=machdr" in text and "StateDirectory=" in text
    # the unit names the installed venv; point it at this one so ExecStart exists
    p = tmp_path / unit
    p.write_text(text.replace("/opt/machdr/.venv/bin", str(Path(sys.executable).parent)))
    r = subprocess.run([tool, "verify", str(p)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_shipped_configs_are_the_secure_ones():
    a = agent_config.load(DEPLOY / "agent.toml")
    c = cloud_config.load(DEPLOY / "cloud.toml")
    assert a.zenoh.role_file == "agent" and c.zenoh.role_file == "router"
    assert not (a.zenoh.allow_insecure or c.zenoh.allow_insecure)
    assert a.security.require_signature and a.security.public_keys and c.signing.private_key
    assert Path(c.cloud.data_dir).is_absolute() and Path(a.daemon.state_dir).is_absolute()
    assert c.machine_spec("mcu5x") == "mcu5x" and not c.http.enabled
    m, _ = zconf.client_section(DEPLOY / "monitor.toml", None, "test")
    assert m.role_file == "monitor" and not m.allow_insecure


@needs_openssl
def test_shipped_zenoh_sections_open_tls_with_nothing_exposed(tmp_path, caplog):
    make_fleet(tmp_path, ["router-cloud", "agent-mcu5x", "monitor-ops"])
    port = free_port()
    files = deploy_copy(tmp_path, port)
    a, c = agent_config.load(files["agent"]), cloud_config.load(files["cloud"])
    m, resolve = zconf.client_section(files["monitor"], None, "test")
    router = c.zenoh.checked_config(c.path, "cloud", may_listen=True)
    agent = a.zenoh.checked_config(a.path, "agent")
    assert zconf.exposure(router) == [] and zconf.exposure(agent, may_listen=False) == []
    assert json.loads(router.get_json("listen/endpoints")) == [f"tls/0.0.0.0:{port}"]
    assert json.loads(agent.get_json("transport/link/rx/max_message_size")) == a.zenoh.max_message_bytes
    with zconf.opened(router, "router") as r, zconf.opened(agent, "agent") as s, \
            zconf.client_session(m, resolve, "monitor") as mon:
        wait_for(lambda: list(s.info.routers_zid()) == [r.info.zid()], 5, "the agent's link")
        assert list(mon.info.routers_zid()) == [r.info.zid()]
    assert "INSECURE" not in caplog.text


def test_plain_tcp_off_loopback_is_refused_unless_allowed(tmp_path, caplog):
    doc = {"zenoh": {"connect": ["tcp/192.0.2.7:7447"]}}
    a = agent_config.parse(doc)
    with pytest.raises(zconf.InsecureConfig) as e:
        agent_build(a)
    line = e.value.oneline()
    assert "plain tcp/192.0.2.7:7447 is not on loopback" in line and "allow_insecure" in line
    assert "role_file" in line and "\n" not in line
    c = cloud_config.parse({"zenoh": {"listen": ["tcp/0.0.0.0:7447"]}, "cloud": {"data_dir": str(tmp_path)}})
    with pytest.raises(zconf.InsecureConfig, match="tcp/0.0.0.0:7447"):
        cloud_build(c)
    # allowed explicitly: built, and said loudly
    ok = agent_config.parse({"zenoh": {**doc["zenoh"], "allow_insecure": True}})
    with caplog.at_level(logging.WARNING):
        d, agent = agent_build(ok, driver="sim")
    agent.audit.close()
    assert "INSECURE machdr-agent: plain tcp/192.0.2.7:7447" in caplog.text
    assert "recommendations are accepted unsigned over tcp/192.0.2.7:7447" in caplog.text
    # loopback is the demo's and the tests': nothing to say
    assert zconf.exposure(zconf.config("router", listen=["tcp/127.0.0.1:7447", "tcp/[::1]:7447"])) == []


@pytest.mark.parametrize("cfg, problem", [
    (lambda: zconf.config("peer", listen=["tcp/10.1.2.3:7447"]), "plain tcp/10.1.2.3:7447"),
    (lambda: zconf.config("client", connect=["tcp/cloud.example.com:7447"]), "plain tcp/cloud.example.com"),
    (lambda: _tls_router(mtls=False), "without mutual authentication"),
    (lambda: _tls_router(mtls=True), "without access control"),
])
def test_exposure_names_each_open_door(cfg, problem):
    assert any(problem in p for p in zconf.exposure(cfg(), may_listen=True))


def test_an_agent_needs_no_listener():
    c = zconf.config("peer", listen=["tls/0.0.0.0:7447"])
    assert any("nobody needs to dial in" in p for p in zconf.exposure(c, may_listen=False))


def test_role_file_and_endpoints_together_are_a_mistake():
    with pytest.raises(ConfigError, match="role_file replaces connect"):
        agent_config.parse({"zenoh": {"role_file": "agent", "connect": ["tcp/127.0.0.1:7447"]}})


def _tls_router(mtls: bool):
    c = zconf.config("router", listen=["tls/0.0.0.0:7447"])
    c.insert_json5("transport/link/tls", json.dumps({"enable_mtls": mtls}))
    return c
