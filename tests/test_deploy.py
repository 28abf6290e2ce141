"""The deploy files are valid: systemd units verify, example configs load, Zenoh configs open."""

import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from machdr.agent import config as agent_config
from machdr.cloud import config as cloud_config
from machdr.shared import zconf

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


def test_example_configs_load():
    a = agent_config.load(DEPLOY / "agent.toml")
    c = cloud_config.load(DEPLOY / "cloud.toml")
    assert a.zenoh.connect and c.zenoh.listen
    assert c.machine_spec("mcu5x") == "mcu5x"


def test_cloud_zenoh_section_opens_a_router_and_an_agent_connects():
    c = cloud_config.load(DEPLOY / "cloud.toml")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    listen = [e.replace("0.0.0.0:7447", f"127.0.0.1:{port}") for e in c.zenoh.listen]
    a = agent_config.load(DEPLOY / "agent.toml")
    connect = [e.replace("7447", str(port)) for e in a.zenoh.connect]
    with zconf.router(listen) as r, zconf.session("client", connect=connect,
                                                  connect_timeout_ms=3000) as s:
        assert list(s.info.routers_zid()) == [r.info.zid()]
