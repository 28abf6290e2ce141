"""The fleet's processes for tests: `machdr-cloud run --role ...` on one shared PostgreSQL history.

``Fleet(root, url)`` writes one cloud.toml per process (same data dir, same [store] url, its
own [zenoh] endpoints and [monitor] shard) and starts, stops and SIGKILLs them by name; the
machine is the built-in mcu5x without sync groups (each axis its own group, as tests/cloud/tunekit).
"""

from __future__ import annotations

import signal
import subprocess
from pathlib import Path

from tests.cloud import tunekit
from tests.testkit import spawn, toml_text


def cloud_doc(root: Path, url: str, *, connect=(), listen=(), lease_s: float = 2.0,
              workers: int = 1, monitor: dict | None = None, **cloud) -> dict:
    return {"cloud": {"data_dir": str(root / "cloud-data"), "workers": workers, **cloud},
            "store": {"url": url, "lease_s": lease_s, "poll_s": 0.2},
            "zenoh": {"listen": list(listen), "connect": list(connect)},
            "monitor": {"summary_s": 1.0, **(monitor or {})},
            "machines": {"mcu5x": {"file": str(root / "mcu5x-ungrouped.toml")}}}


class Fleet:
    def __init__(self, root: Path, url: str):
        self.root, self.url = root, url
        tunekit.machine_file(root)
        (root / "cloud-data").mkdir(exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, role: str, **doc) -> subprocess.Popen:
        cfg = self.root / f"{name}.toml"
        cfg.write_text(toml_text(cloud_doc(self.root, self.url, **doc)))
        self.procs[name] = p = spawn(self.root, name, "machdr-cloud", "run", "-c", str(cfg), "--role", role)
        return p

    def stop(self, name: str, sig=signal.SIGTERM) -> int:
        p = self.procs.pop(name)
        p.send_signal(sig)
        return p.wait(timeout=30)

    def stop_all(self) -> None:
        for name in list(self.procs):
            try:
                self.stop(name)
            except Exception:
                p = self.procs.pop(name, None)
                if p is not None:
                    p.kill()

    def log(self, name: str) -> str:
        return (self.root / f"{name}.log").read_text(errors="replace")
