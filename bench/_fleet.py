"""Simulated fleets for the Zenoh benchmarks: machine sessions in child processes, a metered cloud.

    python -m bench._fleet machines SPEC.json   # N machine sessions: monitoring, status, captures
    python -m bench._fleet cloud SPEC.json      # cloud.service.build(cfg), AgentWatch metered

A *machines* child opens one Zenoh client session per machine (like one agent each): a liveliness
token, an AgentStatus every ``status_period_s``, one advanced publisher per axis configured as the
agent's ``Monitor`` does, and optionally captures recorded with the simulator before the start and
uploaded through the agent's own ``Spool``/``publish.flush``. It prints ``ready``, waits for
``go T0`` on stdin, runs its phases against the wall clock and prints ``result {json}``.

A *cloud* child is the real cloud daemon (``cloud.service.build``) with thin wrappers on three
bound methods, so the numbers are measured inside the cloud process: ``AgentWatch._on_monitor``
(arrival time, the block the cloud parsed), ``AgentWatch._summarise`` (event-loop time of the
history writes) and ``Work.publish`` (when each recommendation leaves). It prints ``ready`` once
its subscriptions are declared and writes ``meter.npz`` + ``meter.json`` after SIGTERM.

Everything is 127.0.0.1; every loop is bounded in count and time.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import resources
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
AXES = ("X", "Y", "Z", "A", "C")
PHASE_SEQ = 10_000_000          # phase i numbers its blocks from i * PHASE_SEQ
CLK_TCK = os.sysconf("SC_CLK_TCK")


# --- parent-side helpers -----------------------------------------------------------------------

@contextmanager
def workdir(prefix: str) -> Iterator[Path]:
    """A temporary folder, or ``$MACHDR_BENCH_DIR/<prefix>`` kept for a look afterwards."""
    keep = os.environ.get("MACHDR_BENCH_DIR")
    if keep:
        d = Path(keep) / prefix
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
        yield d
        return
    with tempfile.TemporaryDirectory(prefix=f"machdr-{prefix}-") as td:
        yield Path(td)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_s(pid: int | str = "self") -> float:
    """User + system CPU seconds of a process (all threads, Rust ones included)."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / CLK_TCK
    except (OSError, IndexError, ValueError):
        return math.nan


def rss_mb(pid: int | str = "self", field: str = "VmRSS") -> float:
    """Resident memory in MB: ``VmRSS`` (all), ``RssAnon`` (private heap), ``RssShmem`` (shared
    memory mapped, e.g. Zenoh's SHM segments of other processes on the same host)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return math.nan


def pct(xs, qs=(50, 90, 99, 100)) -> list[float]:
    a = np.asarray(xs, float)
    return [float(np.percentile(a, q)) for q in qs] if a.size else [math.nan] * len(qs)


def write_machine(d: Path, mid: str) -> Path:
    """A copy of the built-in mcu5x with its own id and no sync group (every axis tunes alone,
    so one capture of one axis is enough for a recommendation)."""
    text = resources.files("machdr.shared.machines").joinpath("mcu5x.toml").read_text()
    text = text.replace('id = "mcu5x"', f'id = "{mid}"', 1)
    text = text.replace('sync_groups = [["X", "Y", "Z", "A", "C"]]', "sync_groups = []", 1)
    p = d / "machines" / f"{mid}.toml"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


def write_cloud(d: Path, endpoint: str, machines: list[str] = (), workers: int = 2,
                summary_s: float = 10.0) -> Path:
    lines = ["[cloud]", 'data_dir = "cloud-data"', f"workers = {workers}", 'log_level = "INFO"',
             "[zenoh]", "listen = []", f'connect = ["{endpoint}"]',
             "[monitor]", f"summary_s = {summary_s}"]
    for mid in machines:
        lines += [f"[machines.{mid}]", f'file = "{write_machine(d, mid)}"']
    p = d / "cloud.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


class Child:
    """A child process speaking the ready / go / result protocol on its stdin and stdout."""

    def __init__(self, role: str, spec: dict, workdir: Path, name: str):
        self.name = name
        path = workdir / f"{name}.json"
        path.write_text(json.dumps(spec))
        self.log_path = workdir / f"{name}.log"
        self._log = open(self.log_path, "ab")
        self.p = subprocess.Popen([sys.executable, "-m", "bench._fleet", role, str(path)], cwd=ROOT,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log,
                                  text=True, bufsize=1)
        self.pid = self.p.pid

    def expect(self, word: str, timeout_s: float):
        """The next stdout line starting with ``word`` (its rest parsed as JSON if any)."""
        box: list = []

        def read():
            for line in self.p.stdout:
                if line.startswith(word):
                    box.append(line[len(word):].strip())
                    return
        t = threading.Thread(target=read, daemon=True)
        t.start()
        t.join(timeout_s)
        if not box:
            raise RuntimeError(f"{self.name}: no '{word}' within {timeout_s:g} s "
                               f"(rc {self.p.poll()}); log tail:\n{self.tail()}")
        return json.loads(box[0]) if box[0] else None

    def send(self, line: str) -> None:
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def stop(self, timeout_s: float = 20.0) -> int | None:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._log.close()
        return self.p.returncode

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def load_meter(workdir: Path) -> tuple[dict, dict]:
    """The cloud's meter: arrays per received monitor block, and the JSON side (keys, timings)."""
    z = np.load(workdir / "meter.npz")
    return {k: z[k] for k in z.files}, json.loads((workdir / "meter.json").read_text())


def monitor_stats(arr: dict, keys: list[str], sent: dict[str, int], phase: int) -> dict:
    """Loss and latency of one phase at the cloud. ``sent``: blocks sent per "machine/axis"."""
    lo, hi = phase * PHASE_SEQ, (phase + 1) * PHASE_SEQ
    idx = {k: i for i, k in enumerate(keys)}
    mine = [idx[k] for k in sent if k in idx]
    sel = (arr["seq"] >= lo) & (arr["seq"] < hi) & np.isin(arr["key"], mine)
    kidx, seq = arr["key"][sel], arr["seq"][sel] - lo
    got: dict[str, set] = {}
    for k, s in zip(kidx.tolist(), seq.tolist()):
        got.setdefault(keys[k], set()).add(s)
    n_sent = sum(sent.values())
    n_recv = int(sel.sum())
    unique = sum(len(v) for v in got.values())
    gaps = gap_runs = 0
    for key, n in sent.items():
        s = got.get(key, set())
        miss = [i for i in range(n) if i not in s]
        gaps += len(miss)
        gap_runs += sum(1 for j, i in enumerate(miss) if j == 0 or miss[j - 1] != i - 1)
    t_in, t_out = arr["t_in"][sel], arr["t_out"][sel]
    return {"sent": n_sent, "received": n_recv, "unique": unique, "duplicates": n_recv - unique,
            "missing_by_seq": gaps, "gap_runs": gap_runs, "lost_by_count": n_sent - unique,
            "samples": int(arr["n"][sel].sum()),
            "lat_end_ms": pct((t_in - arr["t_end"][sel]) * 1e3),
            "lat_put_ms": pct((t_in - arr["t_pub"][sel]) * 1e3),
            "handle_us": pct((t_out - t_in) * 1e6),
            "first_in": float(t_in.min()) if t_in.size else math.nan,
            "last_in": float(t_in.max()) if t_in.size else math.nan}


# --- machines child ----------------------------------------------------------------------------

class Machine:
    """One simulated machine: its own session, liveliness token, status and per-axis publishers."""

    def __init__(self, mid: str, spec: dict):
        import zenoh.ext as zx
        from machdr.shared import topics, zconf
        from machdr.shared.gains import Gains
        import zenoh
        self.mid = mid
        conf = zconf.config("client", connect=[spec["endpoint"]], connect_timeout_ms=10_000,
                            lease_ms=spec.get("lease_ms", 2000))
        if not spec.get("shm", False):
            # machines sit on other hosts than the cloud: real TCP, as in a deployment (on one
            # host Zenoh would pass large payloads through a 16 MB SHM segment per session)
            conf.insert_json5("transport/shared_memory/enabled", "false")
        self.s = zenoh.open(conf)
        self.tok = self.s.liveliness().declare_token(topics.alive(mid))
        self.status_pub = self.s.declare_publisher(topics.status(mid),
                                                   encoding=zenoh.Encoding.APPLICATION_JSON)
        self.pubs = {ax: zx.declare_advanced_publisher(   # as agent.monitoring.Monitor declares them
            self.s, topics.monitor(mid, ax), encoding=zenoh.Encoding.APPLICATION_JSON,
            cache=zx.CacheConfig(max_samples=50),
            sample_miss_detection=zx.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None),
            publisher_detection=True) for ax in AXES}
        self.gains = Gains(kpp=32.0, kvp=10.0, kvi=1000.0)
        self.sent: dict[int, dict[str, int]] = {}
        self.uploads: list[dict] = []

    def status(self) -> None:
        from machdr.shared.recommendation import AgentStatus
        st = AgentStatus(machine_id=self.mid, machine_name="bench", driver="sim", policy="manual",
                         at=time.time(), gains={ax: self.gains for ax in AXES})
        self.status_pub.put(st.to_bytes())

    def close(self) -> None:
        for x in [*self.pubs.values(), self.status_pub, self.tok]:
            try:
                x.undeclare()
            except Exception:
                pass
        self.s.close()


class Blocks:
    """MonitorBlock payloads: built with pydantic per block (``model``, as the agent does) or
    from a pre-serialised block with seq and t0_s patched in (``template``: a cheap generator)."""

    SEQ, T0 = 987654321, 0.123456789

    def __init__(self, mid: str, gains, rate_hz: float, n: int, mode: str):
        from machdr.shared.recommendation import MonitorBlock
        self.mode, self.rate_hz, self.n = mode, rate_hz, n
        t = np.arange(n) / rate_hz
        self.sig = {}
        self.tpl = {}
        for i, ax in enumerate(AXES):
            w = 2 * math.pi * (1 + i)
            self.sig[ax] = dict(position=(0.1 * np.sin(w * t)).tolist(),
                                following_error=(1e-5 * np.cos(w * t)).tolist(),
                                current_a=(3.0 * np.sin(w * t + 0.3)).tolist(),
                                speed_rad_s=(20.0 * np.cos(w * t)).tolist())
            b = MonitorBlock(machine_id=mid, axis=ax, seq=self.SEQ, t0_s=self.T0, rate_hz=rate_hz,
                             gains=gains, state="running", **self.sig[ax]).to_bytes()
            head, rest = b.split(b'"seq":%d' % self.SEQ)
            mid_, tail = rest.split(b'"t0_s":%r' % self.T0)
            self.tpl[ax] = (head + b'"seq":', mid_ + b'"t0_s":', tail)
        self.mid, self.gains = mid, gains

    def payload(self, ax: str, seq: int, t0_s: float) -> bytes:
        if self.mode == "template":
            a, b, c = self.tpl[ax]
            return b"%s%d%s%r%s" % (a, seq, b, t0_s, c)
        from machdr.shared.recommendation import MonitorBlock
        return MonitorBlock(machine_id=self.mid, axis=ax, seq=seq, t0_s=t0_s, rate_hz=self.rate_hz,
                            gains=self.gains, state="running", **self.sig[ax]).to_bytes()


def _stream(machines: list[Machine], t0: float, ph: dict, index: int, lag: list,
            offsets: dict[str, float]) -> None:
    """One monitoring phase. Machine m's block k is due at its end,
    t0 + start + (k + 1 + offset_m)·block_s (``offset_m`` in [0, 1): independent machines are not
    in phase; 0 for all is the worst case, every machine at once). Late blocks go out at once
    (catch-up), none after the phase's end + grace."""
    n, rate = int(ph["block_n"]), float(ph["rate_hz"])
    block_s = n / rate
    k_total = int(round(ph["duration_s"] * rate / n))
    start = t0 + ph["start_s"]
    hard_end = start + ph["duration_s"] + ph.get("grace_s", 2.0)
    if ph.get("machines") is not None:   # a step with only some of the machines
        machines = [m for m in machines if m.mid in set(ph["machines"])]
    gens = {m.mid: Blocks(m.mid, m.gains, rate, n, ph.get("mode", "model")) for m in machines}
    order = sorted(machines, key=lambda m: offsets.get(m.mid, 0.0))
    for m in machines:
        m.sent[index] = {ax: 0 for ax in AXES}
    for k in range(k_total):
        seq = index * PHASE_SEQ + k
        for m in order:
            off = offsets.get(m.mid, 0.0)
            due = start + (k + 1 + off) * block_s
            now = time.time()
            if now < due:
                time.sleep(due - now)
            elif now > hard_end:
                return
            g, t_blk = gens[m.mid], start + (k + off) * block_s
            for ax in AXES:
                m.pubs[ax].put(g.payload(ax, seq, t_blk), attachment=repr(time.time()).encode())
                m.sent[index][ax] += 1
            lag.append(time.time() - due)


def _upload_once(m: Machine, spool, settings, resend_s: float, deadline: float) -> dict:
    """As the agent daemon's ``Uploads``: flush; no ack → flush again every ``resend_s``."""
    from machdr.agent.publish import flush
    rec = {"machine": m.mid, "t_sent": time.time(), "attempts": 0, "status": None}
    while time.time() < deadline:
        rec["attempts"] += 1
        res = flush(spool, m.s, m.mid, settings)
        mine = res[0] if res else None
        if mine is not None and mine.ack is not None:
            rec.update(status=mine.ack.status, t_acked=time.time(), capture_id=mine.capture_id)
            return rec
        rec["note"] = mine.note if mine else "nothing pending"
        time.sleep(max(0.0, min(resend_s, deadline - time.time())))
    return rec


def machines_main(spec: dict) -> None:
    from machdr.agent.config import UploadSection
    workdir = Path(spec["workdir"])
    ms: list[Machine] = []
    threads: list[threading.Thread] = []
    try:
        for mid in spec["machines"]:
            ms.append(Machine(mid, spec))
        spools = _prepare_captures(ms, spec, workdir) if spec.get("captures") else {}
        print("ready", flush=True)
        line = sys.stdin.readline().split()
        if not line or line[0] != "go":
            return
        t0 = float(line[1])
        stop = threading.Event()
        lag: dict[int, list] = {i: [] for i in range(len(spec["phases"]))}

        def status_loop():
            period = spec.get("status_period_s", 2.0)
            while not stop.wait(period):
                for m in ms:
                    m.status()

        def stream_all():
            for i, ph in enumerate(spec["phases"]):
                _stream(ms, t0, ph, i, lag[i], spec.get("offsets", {}))

        threads.append(threading.Thread(target=status_loop, daemon=True))
        threads.append(threading.Thread(target=stream_all, daemon=True))
        cap = spec.get("captures") or {}
        settings = UploadSection(**cap.get("upload", {}))
        deadline = t0 + cap.get("deadline_s", 120.0)
        for (mid, rnd), (spool, at_s) in spools.items():
            m = next(x for x in ms if x.mid == mid)

            def up(m=m, spool=spool, at_s=at_s, rnd=rnd):
                time.sleep(max(0.0, t0 + at_s - time.time()))
                r = _upload_once(m, spool, settings, cap.get("resend_s", 5.0), deadline)
                m.uploads.append(dict(r, round=rnd))
            threads.append(threading.Thread(target=up, daemon=True))
        c0 = os.times()
        for t in threads:
            t.start()
        for t in threads[1:]:
            t.join(max(0.0, deadline + 10 - time.time()))
        stop.set()
        threads[0].join(5)
        c1 = os.times()
        out = {"sent": {m.mid: m.sent for m in ms},
               "uploads": [u for m in ms for u in m.uploads],
               "lag_ms": {i: pct(np.asarray(v) * 1e3) for i, v in lag.items()},
               "cpu_s": (c1.user - c0.user) + (c1.system - c0.system)}
        print("result " + json.dumps(out), flush=True)
    finally:
        for m in ms:
            m.close()


def _prepare_captures(ms: list[Machine], spec: dict, workdir: Path) -> dict:
    """Record every planned capture with the simulator now (before the clock starts) and spool
    each in its own spool, so each upload sends exactly that capture."""
    from machdr.agent import capture as cap
    from machdr.agent.config import default
    from machdr.agent.drivers import open_driver
    from machdr.agent.spool import Spool
    from machdr.shared import machine as machines
    c = spec["captures"]
    cfg, out = default(), {}
    if "plot_rate_hz" in c:   # the 1 kHz plot channel is half the recording time; 0 turns it off
        cfg = cfg.model_copy(update={"excitation": cfg.excitation.model_copy(
            update={"plot_rate_hz": c["plot_rate_hz"]})})
    for i, m in enumerate(ms):
        mach = machines.load(workdir / "machines" / f"{m.mid}.toml")
        ax = c["axis"][m.mid]
        for rnd, at_s in enumerate(c["at_s"][m.mid]):
            drv = open_driver("sim", mach, cfg, seed=1000 * rnd + i)
            try:
                plan = cap.plan_capture(mach, ax, ["velocity", "position"], cfg, drv.read_gains(ax),
                                        drv.read_state(ax).position, duration_s=c["duration_s"],
                                        machine_id=m.mid)
                plan.check()
                res = cap.run(drv, plan, workdir / "captures" / m.mid, driver_name="sim")
            finally:
                drv.close()
            sp = Spool(workdir / "spool" / m.mid / f"r{rnd}")
            sp.add(res.path)
            out[(m.mid, rnd)] = (sp, at_s)
    return out


# --- cloud child -------------------------------------------------------------------------------

class Meter:
    """Wraps bound methods of the running cloud's components; records what the cloud sees."""

    def __init__(self, parts: dict):
        self.watch, self.work = parts["agents"], parts["pipeline"]
        self.keys: dict[str, int] = {}
        self.rows: list[tuple] = []
        self.unparsed = 0
        self.summaries: list[tuple[float, float]] = []
        self.published: list[tuple[str, float]] = []
        self._last: dict[str, int] = {}
        w = self.watch
        on_monitor, summarise, publish = w._on_monitor, w._summarise, self.work.publish

        def metered_monitor(smp):
            t_in = time.time()
            on_monitor(smp)
            t_out = time.time()
            key = str(smp.key_expr)
            p = key.split("/")
            mid, ax = p[1], p[3]
            # the watch keeps running sums only: parse the block here for seq and times
            from machdr.shared.recommendation import MonitorBlock
            try:
                blk = MonitorBlock.from_bytes(smp.payload.to_bytes())
            except Exception:
                self.unparsed += 1
                return
            att = smp.attachment
            t_pub = float(att.to_bytes()) if att is not None else math.nan
            k = self.keys.setdefault(f"{mid}/{ax}", len(self.keys))
            self.rows.append((k, blk.seq, len(blk.following_error),
                              blk.t0_s + len(blk.following_error) / blk.rate_hz, t_pub, t_in, t_out))

        def metered_summarise():
            t = time.perf_counter()
            summarise()
            self.summaries.append((time.time(), time.perf_counter() - t))

        def metered_publish(rec):
            publish(rec)
            self.published.append((rec.machine_id, time.time()))

        w._on_monitor, w._summarise, self.work.publish = metered_monitor, metered_summarise, metered_publish

    def dump(self, d: Path) -> None:
        a = np.array(self.rows, float).reshape(-1, 7)
        np.savez(d / "meter.npz", key=a[:, 0].astype(np.int64), seq=a[:, 1].astype(np.int64),
                 n=a[:, 2].astype(np.int64), t_end=a[:, 3], t_pub=a[:, 4], t_in=a[:, 5], t_out=a[:, 6])
        (d / "meter.json").write_text(json.dumps({
            "keys": sorted(self.keys, key=self.keys.get), "unparsed": self.unparsed,
            "summaries": self.summaries, "published": self.published, "threads": _threads()}))


def _threads() -> dict[str, float]:
    """CPU seconds per thread name of this process (Zenoh's Rust threads are named)."""
    out: dict[str, float] = {}
    for t in Path("/proc/self/task").iterdir():
        try:
            comm = (t / "comm").read_text().strip()
            f = (t / "stat").read_text().rsplit(")", 1)[1].split()
            name = comm.rstrip("0123456789-_") or comm
            out[name] = out.get(name, 0.0) + (int(f[11]) + int(f[12])) / CLK_TCK
        except (OSError, IndexError, ValueError):
            pass
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def cloud_main(spec: dict) -> int:
    from machdr.cloud import config, service
    from machdr.shared.daemon import setup_logging
    workdir = Path(spec["workdir"])
    cfg = config.load(spec["config"])
    setup_logging(cfg.cloud.log_level)
    d, parts = service.build(cfg)
    meter = Meter(parts) if spec.get("meter", True) else None
    if spec.get("gc_disable"):   # diagnosis only: are the stalls the cyclic collector's?
        import gc
        gc.disable()

    class Ready:   # last component: its on_ready runs after every other declaration
        name = "bench-ready"

        async def start(self, daemon):
            parts["zenoh"].on_ready(lambda: print("ready", flush=True))

        async def close(self):
            pass
    d.components.append(Ready())
    try:
        return d.run()
    finally:
        if meter is not None:
            meter.dump(workdir)


def main(argv: list[str]) -> int:
    role, path = argv
    spec = json.loads(Path(path).read_text())
    if role == "machines":
        machines_main(spec)
        return 0
    if role == "cloud":
        return cloud_main(spec)
    raise SystemExit(f"unknown role {role!r}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
