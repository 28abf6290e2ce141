"""The shipped fleet configs (deploy/fleet/*.toml, deploy/zenoh/*-mesh.json5) load, and open a
TLS + access-controlled mesh: two routers connected, an agent on router A and a cloud process on
router B exchanging status and recommendations; router A closed, the agent fails over to B.
Only paths, hosts and ports are changed from the shipped files."""

from __future__ import annotations

import json
import queue
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from machdr.cloud import config as cloud_config
from machdr.shared import topics, zsecurity
from machdr.shared.zconf import opened

from tests.pki import make_fleet, needs_openssl
from tests.testkit import free_port, wait_for

DEPLOY = Path(__file__).resolve().parents[3] / "deploy"


def _copy(tmp: Path, ports: dict[str, int]) -> dict[str, Path]:
    out = {}
    for f in (DEPLOY / "fleet").glob("*.toml"):
        text = f.read_text().replace("/etc/machdr/tls/", f"{tmp}/tls/").replace(
            "/etc/machdr/keys/", f"{tmp}/keys/").replace('"../zenoh/', f'"{DEPLOY}/zenoh/').replace(
            'LISTEN_HOST = "0.0.0.0"', 'LISTEN_HOST = "127.0.0.1"')
        for r, port in ports.items():
            text = text.replace(f"router-{r}.example.com:7447", f"localhost:{port}")
        if f.stem.startswith("router-"):
            text = text.replace('LISTEN_PORT = "7447"', f'LISTEN_PORT = "{ports[f.stem[-1]]}"')
        out[f.stem] = tmp / f.name
        out[f.stem].write_text(text)
    return out


def test_every_fleet_config_loads_with_its_role():
    for f in (DEPLOY / "fleet").glob("*.toml"):
        c = cloud_config.load(f)
        assert c.cloud.role == f.stem.split("-")[0], f
        assert c.zenoh.role_file and not c.zenoh.allow_insecure, f
        if c.cloud.role != "router":
            assert c.store.url.startswith("postgresql://") and Path(c.cloud.data_dir).is_absolute()


@needs_openssl
def test_the_fleet_mesh_runs_tls_with_access_control_and_fails_over(tmp_path):
    make_fleet(tmp_path, ["router-a", "router-b", "cloud", "agent-mcu5x"])
    ports = {"a": free_port(), "b": free_port()}
    files = _copy(tmp_path, ports)
    cfg = {n: cloud_config.load(p) for n, p in files.items()}
    zc = {n: c.zenoh.checked_config(c.path, n, may_listen=(c.cloud.role == "router"))
          for n, c in cfg.items()}
    tls = tmp_path / "tls"
    agent = zsecurity.load_role(DEPLOY / "zenoh" / "agent-mesh.json5", {
        "CA_CERT": tls / "fleet-ca.pem", "AGENT_CERT": tls / "agent-mcu5x.pem",
        "AGENT_KEY": tls / "agent-mcu5x.key"},
        {"upstream": [f"localhost:{ports['a']}", f"localhost:{ports['b']}"]})
    status, recs = queue.Queue(), queue.Queue()
    with opened(zc["router-a"], "router a") as ra, opened(zc["router-b"], "router b"):
        with opened(agent, "agent") as ag:     # only A is up when the agent opens: it joins A
            worker = cloud_config.load(files["worker"]).zenoh.checked_config(
                cfg["worker"].path, "worker").get_json("connect/endpoints")
            assert json.loads(worker) == [f"tls/localhost:{ports['a']}", f"tls/localhost:{ports['b']}"]
            only_b = zc["worker"]
            only_b.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{ports['b']}"]))
            with opened(only_b, "worker on b") as w:
                s1 = w.declare_subscriber(topics.status("mcu5x"), lambda smp: status.put(smp.payload.to_bytes()))
                s2 = ag.declare_subscriber(topics.recommendation("mcu5x", "X"),
                                           lambda smp: recs.put(smp.payload.to_bytes()))
                try:
                    def through(n):
                        ag.put(topics.status("mcu5x"), f"status {n}")
                        w.put(topics.recommendation("mcu5x", "X"), f"rec {n}")
                        try:
                            return status.get(timeout=0.3) and recs.get(timeout=0.3)
                        except queue.Empty:
                            return None
                    wait_for(lambda: through(1), 20, "status A->B and a recommendation B->A")
                    ra.close()                 # router A goes away: the agent fails over to B
                    wait_for(lambda: through(2), 30, "the same through router B alone")
                finally:
                    s1.undeclare()
                    s2.undeclare()


UNITS = {"machdr-cloud-router@.service": "router-a", "machdr-cloud-ingest.service": None,
         "machdr-cloud-monitor@.service": "0", "machdr-cloud-worker@.service": "1"}


@pytest.mark.parametrize("unit", sorted(UNITS))
def test_the_role_units_verify_and_name_their_role_and_config(unit, tmp_path):
    text = (DEPLOY / "systemd" / unit).read_text()
    role = unit.split("-")[2].split("@")[0].split(".")[0]
    assert f"run --role {role} --config /etc/machdr/fleet/" in text
    assert "Restart=on-failure" in text and "User=machdr" in text
    inst = UNITS[unit]
    cfg = re.search(r"--config /etc/machdr/fleet/(\S+)", text)[1].replace("%i", inst or "")
    assert (DEPLOY / "fleet" / cfg).is_file(), cfg   # the unit's config is shipped
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed on this machine")
    p = tmp_path / (unit.replace("@", f"@{inst}") if inst else unit)
    p.write_text(text.replace("/opt/machdr/.venv/bin", str(Path(sys.executable).parent)))
    r = subprocess.run([tool, "verify", str(p)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
