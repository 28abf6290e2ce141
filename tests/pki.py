"""A fleet's credentials for tests (deploy/zenoh/README.md's openssl recipe, the cloud's Ed25519
signing key) and the shipped deploy/ configs with only their paths and ports changed."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from machdr.shared import signing

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None,
                                   reason="openssl is not installed (apt-get install -y openssl)")


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_ca(d: Path, name: str = "fleet-ca") -> None:
    _openssl("req", "-x509", "-new", "-nodes", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}",
             cwd=d)


def make_cert(d: Path, ca: str, cn: str) -> None:
    """A certificate for ``cn`` (router-<n>, agent-<m>, monitor-<n>, cloud), signed by ``ca``."""
    (d / f"{cn}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n"
                                 "extendedKeyUsage=serverAuth,clientAuth\n"
                                 "basicConstraints=critical,CA:FALSE\n")
    _openssl("req", "-new", "-nodes", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256",
             "-keyout", f"{cn}.key", "-out", f"{cn}.csr", "-subj", f"/CN={cn}", cwd=d)
    _openssl("x509", "-req", "-in", f"{cn}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-out", f"{cn}.pem", "-days", "2", "-extfile", f"{cn}.ext", cwd=d)


def make_fleet(d: Path, cns: list[str]) -> Path:
    """``d/tls`` (fleet-ca and a certificate per CN) and ``d/keys`` (cloud.key/.pub), as the
    deploy configs name them under /etc/machdr."""
    tls, keys = d / "tls", d / "keys"
    tls.mkdir(parents=True)
    keys.mkdir()
    make_ca(tls)
    for cn in cns:
        make_cert(tls, "fleet-ca", cn)
    k = signing.generate_key()
    signing.save_private_key(k, keys / "cloud.key")
    signing.save_public_key(k, keys / "cloud.pub")
    return d


def deploy_copy(d: Path, port: int, names=("agent", "cloud", "monitor"), creds: Path | None = None,
                **extra: str) -> dict[str, Path]:
    """The shipped deploy/<name>.toml files written to ``d`` with their paths changed
    (/etc/machdr/{tls,keys} to ``creds`` (default ``d``) as made by :func:`make_fleet`,
    /var/lib/machdr-{agent,cloud} to ``d``/{agent-state,cloud-data}), and the router's port and
    host, nothing else; ``extra`` maps more shipped text to its replacement (e.g. the fleet's
    machine list). Each replacement must match, so a change to the shipped files that this does
    not cover fails here."""
    creds = creds or d
    d.mkdir(parents=True, exist_ok=True)
    subs = {"/etc/machdr/tls/": f"{creds}/tls/", "/etc/machdr/keys/": f"{creds}/keys/",
            "/var/lib/machdr-agent": f"{d}/agent-state", "/var/lib/machdr-cloud": f"{d}/cloud-data",
            'PORT = "7447"': f'PORT = "{port}"', **extra}
    if "cloud.example.com" in "".join((DEPLOY / f"{n}.toml").read_text() for n in names):
        subs["cloud.example.com"] = "localhost"
    out = {}
    for name in names:
        text = (DEPLOY / f"{name}.toml").read_text()
        for old, new in subs.items():
            text = text.replace(old, new)
        out[name] = d / f"{name}.toml"
        out[name].write_text(text)
    joined = "".join((DEPLOY / f"{n}.toml").read_text() for n in names)
    missing = [old for old in [*extra, 'PORT = "7447"'] if old not in joined]
    assert not missing, f"deploy files no longer contain {missing}"
    return out
