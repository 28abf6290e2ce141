"""cloud.toml: the cloud service's configuration, validated once; unknown keys are errors.

Relative paths are relative to the config file's folder. Without a file, :func:`default` hosts a
router on tcp/127.0.0.1:7447, keeps its data under ./machdr-data and knows the built-in mcu5x.
"""

from __future__ import annotations

import re
import zlib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from machdr.shared import tomlconfig, zconf
from machdr.shared.tomlconfig import Strict
from machdr.shared.machine import BUILTIN

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Role = Literal["all", "ingest", "monitor", "worker", "router"]


class CloudSection(Strict):
    """[cloud]"""

    data_dir: str = Field("machdr-data", description="history (SQLite) and capture files; every "
                          "process of a fleet shares the capture files here (one shared folder)")
    workers: Annotated[int, Field(ge=1, le=64)] = 2
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    role: Role = Field("all", description="all: every part in this process (one machine); ingest, "
                       "monitor, worker, router: one part of a fleet (docs/deploy.md)")


class StoreSection(Strict):
    """[store]: the history database and the job queue's lease."""

    url: str | None = Field(None, description="postgresql://user@host:port/db (the fleet's shared "
                            "history); none: the SQLite file <data_dir>/history.db")
    lease_s: Pos = Field(30.0, description="a claimed job not renewed for this long is taken by "
                         "another worker (its worker died or hangs)")
    poll_s: Pos = Field(0.5, description="how often an idle worker looks for a job")

    @field_validator("url")
    @classmethod
    def _pg(cls, v: str | None) -> str | None:
        if v is None:
            return v
        if not v.startswith(("postgresql://", "postgres://")):
            raise ValueError("must start with postgresql:// (or leave it out for the SQLite file)")
        why = pg_url_problem(v)
        if why:
            raise ValueError(why)
        return v


SECURE_SSLMODES = ("verify-full", "verify-ca")


def pg_url_problem(url: str) -> str | None:
    """Why a PostgreSQL URL is not secure as shipped, or None: a password in the URL (it belongs
    in ~/.pgpass or PGPASSWORD, not in a config file), or a server off loopback without TLS
    that verifies it (sslmode=verify-full or verify-ca; a Unix socket needs none)."""
    from urllib.parse import parse_qs, urlsplit
    parts = urlsplit(url)
    query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    if parts.password or query.get("password"):
        return "no password in the URL: put it in ~/.pgpass or PGPASSWORD"
    netloc = parts.netloc.rsplit("@", 1)[-1]
    hosts = [h for h in (query.get("host", "").split(",") + netloc.split(",")) if h]
    names = (h[1:h.find("]")] if h.startswith("[") else h.rsplit(":", 1)[0] if h.count(":") == 1 else h
             for h in hosts)                       # without the port; a bare IPv6 address as it is
    remote = [n for n in names if not (n.startswith("/") or zconf.is_loopback_host(n))]
    if remote and query.get("sslmode") not in SECURE_SSLMODES:
        return (f"the database on {remote[0]} is off loopback: add ?sslmode=verify-full (with "
                "sslrootcert=<CA file>) so that the history travels over TLS to a verified server")
    return None


class CloudZenoh(zconf.ZenohSection):
    """[zenoh] of cloud.toml: host a router in-process (``listen``, or a router role file) or join
    an existing one as a client (``connect``). Capture chunks are its largest messages."""

    listen: list[str] = ["tcp/127.0.0.1:7447"]
    lease_ms: int | None = Field(2000, gt=0)
    max_message_bytes: Annotated[int, Field(ge=4 * zconf.KiB, le=1 << 30)] = 16 * zconf.MiB + 64 * zconf.KiB

    @model_validator(mode="after")
    def _some_endpoint(self) -> "CloudZenoh":
        if not self.listen and not self.connect and not self.role_file:
            raise ValueError("give listen (in-process router), connect (existing router) or role_file")
        return self

    def router_mode(self) -> bool:
        return bool(self.listen)


class TuningSection(Strict):
    """[tuning]"""

    method: Literal["auto", "two-step", "joint"] = "auto"
    auto_tune: bool = Field(True, description="tune a group as soon as all its axes have models")
    max_step_ratio: Annotated[float, Field(gt=1)] | None = Field(
        2.0, description="largest factor one recommendation may change a gain by (agents refuse "
        "more by default); None: jump straight to the optimum")
    drift_threshold: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.05, description="relative change of an identified group that flags drift")
    structure: Literal["held", "full", "p-pi"] = Field(
        "full", description="full: the gains, a notch at the table mode where it lifts the "
        "bandwidth and the feedforward for the circle test (docs/tuning.md); held: the gains, "
        "with each axis's own filters and feedforward kept; p-pi: the paper's three gains only")
    min_change: Annotated[float, Field(ge=0, lt=1)] = Field(
        0.01, description="a recommendation whose every gain moves by less than this fraction "
        "is recorded (status no_change) but not sent to the agent; 0: send every one")


class MachineEntry(Strict):
    """[machines.<id>]: where the cloud finds a machine's description."""

    file: str
    mass_kg: dict[str, Pos] = Field({}, description="known table masses per linear axis")
    capture_keys: list[str] = Field([], description="PEM files of the machine's Ed25519 public "
                                    "keys; set: its captures must be signed by one of them")


class MonitorSection(Strict):
    """[monitor]: how monitoring streams are summarised into the history."""

    summary_s: Pos = 10.0
    machines: list[str] = Field([], description="this monitor process's shard: these machine ids")
    shard: str | None = Field(None, description="this process's shard as \"i/n\": the machines whose "
                              "crc32(id) mod n is i; neither this nor machines: every machine")

    @model_validator(mode="after")
    def _one_shard(self) -> "MonitorSection":
        if self.machines and self.shard:
            raise ValueError("give machines or shard, not both")
        if self.shard is not None:
            m = re.fullmatch(r"(\d+)/(\d+)", self.shard)
            if not m or not 0 <= int(m[1]) < int(m[2]):
                raise ValueError(f"shard {self.shard!r} must be \"i/n\" with 0 <= i < n, e.g. \"0/2\"")
        return self

    def owns(self, machine_id: str) -> bool:
        """Whether this monitor process takes ``machine_id``."""
        if self.machines:
            return machine_id in self.machines
        if self.shard:
            i, n = (int(x) for x in self.shard.split("/"))
            return zlib.crc32(machine_id.encode()) % n == i
        return True

    def described(self) -> str:
        return (f"machines {', '.join(self.machines)}" if self.machines else
                f"shard {self.shard} (crc32(id) mod n)" if self.shard else "every machine")


class HttpSection(Strict):
    """[http]: the web dashboard served by ``machdr-cloud run``. On loopback it is open to read
    as shipped; any other host needs TLS (tls_cert, tls_key) and the token, and reads then need a
    login (docs/security.md, "The dashboard's HTTP")."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)] = 8787
    token: str | None = Field(None, min_length=16, description="bearer token for actions that "
                              "change a machine (approve, capture) and for the login; none: "
                              "actions disabled")
    tls_cert: str | None = Field(None, description="PEM certificate (chain) served over HTTPS")
    tls_key: str | None = Field(None, description="PEM private key of tls_cert (mode 0600)")
    login: Literal["auto"] | bool = Field("auto", description="reads need the token (bearer, or "
                                          "the session cookie of POST /api/login); auto: when "
                                          "host is not loopback; false is refused off loopback")
    session_s: Pos = Field(43200.0, description="a login session ends this long after login")
    max_request_bytes: Annotated[int, Field(ge=1024, le=10 << 20)] = 65536

    @model_validator(mode="after")
    def _secure_off_loopback(self) -> "HttpSection":
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together: set both PEM files, or neither")
        if self.login is True and self.token is None:
            raise ValueError("login = true needs token (the login's secret)")
        if zconf.is_loopback_host(self.host):
            return self
        where = f"host = {self.host!r} is reachable from the network"
        if self.tls_cert is None:
            raise ValueError(f"{where}: set tls_cert and tls_key (HTTPS), or host = \"127.0.0.1\"")
        if self.token is None:
            raise ValueError(f"{where}: set token (a long random string, the login's secret), "
                             "or host = \"127.0.0.1\"")
        if self.login is False:
            raise ValueError(f"{where}: login = false would open the fleet's data to it; "
                             "remove login (auto), or host = \"127.0.0.1\"")
        return self

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None

    @property
    def login_required(self) -> bool:
        """Whether reads need the token or a session (login true, or auto off loopback)."""
        return self.login is True or (self.login == "auto" and not zconf.is_loopback_host(self.host))


class IngestSection(Strict):
    """[ingest]: which captures are admitted."""

    require_signed_captures: bool = Field(False, description="refuse unsigned captures of every "
                                          "machine, also of those without capture_keys (which "
                                          "then have none stored)")


class SigningSection(Strict):
    """[signing]: the cloud's Ed25519 key; recommendations are signed when it is set."""

    private_key: str | None = Field(None, description="PEM file (mode 0600)")
    ttl_s: Pos = Field(3600.0, description="a recommendation expires this long after signing")


class CloudConfig(Strict):
    cloud: CloudSection = CloudSection()
    store: StoreSection = StoreSection()
    signing: SigningSection = SigningSection()
    ingest: IngestSection = IngestSection()
    http: HttpSection = HttpSection()
    zenoh: CloudZenoh = CloudZenoh()
    tuning: TuningSection = TuningSection()
    monitor: MonitorSection = MonitorSection()
    machines: dict[str, MachineEntry] = {}
    base_dir: str = Field(".", exclude=True)

    def path(self, p: str) -> Path:
        q = Path(p).expanduser()
        return q if q.is_absolute() else Path(self.base_dir) / q

    def machine_spec(self, machine_id: str) -> str | None:
        """The machine file for an id: configured, else a built-in of that name, else None."""
        if machine_id in self.machines:
            f = self.machines[machine_id].file
            return f if f in BUILTIN else str(self.path(f))
        return machine_id if machine_id in BUILTIN else None


def parse(data: dict, source: str = "<cloud.toml>", base_dir: str = ".") -> CloudConfig:
    return tomlconfig.parse(CloudConfig, data, source, base_dir, "deploy/cloud.toml")


def load(path: str | Path) -> CloudConfig:
    """Read and validate the file; a one-line ConfigError names file, key and value."""
    return tomlconfig.load(CloudConfig, path, "cloud config", "deploy/cloud.toml")


def default() -> CloudConfig:
    return CloudConfig()
