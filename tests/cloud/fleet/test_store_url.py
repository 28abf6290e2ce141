"""The history's URL is secure as shipped: no password in a config file, and a database off
loopback only over TLS that verifies the server; loopback and Unix sockets as they are."""

from __future__ import annotations

import re

import pytest
from pydantic import ValidationError

from machdr.cloud import config


@pytest.mark.parametrize("url", [
    "postgresql://machdr@127.0.0.1:5432/machdr",
    "postgresql://machdr@localhost/machdr",
    "postgresql://machdr@[::1]:5432/machdr",
    "postgresql:///machdr?host=/var/run/postgresql",
    "postgresql://machdr@db.example.com:5432/machdr?sslmode=verify-full&sslrootcert=/etc/ca.pem",
    "postgresql://machdr@10.0.0.5/machdr?sslmode=verify-ca",
])
def test_secure_urls_are_taken(url):
    assert config.StoreSection(url=url).url == url


@pytest.mark.parametrize("url, words", [
    ("postgresql://machdr@db.example.com:5432/machdr", "sslmode=verify-full"),
    ("postgresql://machdr@10.0.0.5/machdr?sslmode=require", "sslmode=verify-full"),    # TLS, unverified
    ("postgresql://machdr@127.0.0.1,db.example.com/machdr", "db.example.com"),         # one of several
    ("postgresql://machdr:secret@127.0.0.1/machdr", "~/.pgpass"),
    ("postgresql://machdr@127.0.0.1/machdr?password=secret", "~/.pgpass"),
])
def test_insecure_urls_are_refused_saying_what_to_do(url, words):
    with pytest.raises(ValidationError, match=re.escape(words)):
        config.StoreSection(url=url)


def test_the_shipped_fleet_configs_load():
    from pathlib import Path
    root = Path(__file__).resolve().parents[3] / "deploy" / "fleet"
    for name in ("ingest.toml", "monitor-0.toml", "worker.toml"):
        url = config.load(root / name).store.url
        assert "sslmode=verify-full" in url and "@db.example.com" in url, name
