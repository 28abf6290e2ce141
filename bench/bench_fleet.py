"""Fleet: the cloud as separate processes on PostgreSQL against today's single process, one run.

    python -m bench fleet

Real processes on 127.0.0.1, a throwaway PostgreSQL cluster (bench/_pg.py) and a Zenoh router in
this process; the cloud processes are `machdr-cloud run --role ...` (the bench's metered child for
the monitor, bench/_fleet.py).

1. ``workers``: the same ``N_JOBS`` captures (1 s velocity + position of one axis of its own
   machine, recorded with the simulator once) queued as ingest queues them, tuned by (a) one
   process ``--role all`` with 2 worker threads (today's layout, on the same PostgreSQL), (b) one
   ``--role worker`` process with 1 thread, (c) two such processes. Throughput is jobs / (time from
   queueing to the last done mark). Target: (c) ≥ 1.7 × (b).
2. ``monitoring``: 100 machines stream monitoring at 100 Hz per axis (10-sample blocks, 5 axes:
   5,000 blocks/s) while their 100 captures arrive over 30 s (3.3/s), as in ``bench load``'s issue
   phase, into (a) one ``--role all`` process (SQLite, today), (b) a fleet: one monitor process
   (metered), one ingest, two workers, on PostgreSQL. Target: (b) loses 0 monitoring blocks and
   tunes every capture.

Per-process CPU and throughput are printed for the capacity plan (docs/performance.md).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from machdr.shared import topics, zconf

from . import _pg
from ._fleet import (AXES, Child, cpu_s, free_port, load_meter, monitor_stats, pct, workdir,
                     write_machine)

BIN = Path(sys.executable).parent
N_JOBS = 24
N_MACHINES, PROCS = 100, 4
SPREAD_S, PHASE_S, DRAIN_S = 30.0, 45.0, 30.0
RATE_HZ, BLOCK_N = 100.0, 10


def cloud_toml(d: Path, name: str, endpoint: str, ids: list[str], *, role: str, url: str | None,
               workers: int = 1, summary_s: float = 10.0) -> Path:
    lines = ["[cloud]", f'data_dir = "{d / "cloud-data"}"', f"workers = {workers}", 'log_level = "INFO"',
             f'role = "{role}"']
    if url:
        lines += ["[store]", f'url = "{url}"', "lease_s = 30.0", "poll_s = 0.2"]
    lines += ["[zenoh]", "listen = []", f'connect = ["{endpoint}"]', "[monitor]", f"summary_s = {summary_s}"]
    for mid in ids:
        lines += [f"[machines.{mid}]", f'file = "{d / "machines" / f"{mid}.toml"}"']
    p = d / f"{name}.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def start(d: Path, name: str, cfg: Path) -> subprocess.Popen:
    log = open(d / f"{name}.log", "ab")
    return subprocess.Popen([str(BIN / "machdr-cloud"), "run", "-c", str(cfg)], stdout=log,
                            stderr=subprocess.STDOUT, cwd=d)


def wait_log(d: Path, names: list[str], text: str, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while not all(text in (d / f"{n}.log").read_text(errors="replace") for n in names):
        if time.monotonic() > end:
            raise RuntimeError(f"{names}: no {text!r} within {timeout_s:g} s")
        time.sleep(0.2)


def stop(procs: dict) -> None:
    for p in procs.values():
        p.terminate()
    for p in procs.values():
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()


# --- 1. workers ----------------------------------------------------------------------------------

def record(d: Path, ids: list[str]) -> list[tuple[str, str, Path, object]]:
    """One 1 s capture of one axis per machine (simulator), recorded once for every layout."""
    from machdr.agent import capture as cap
    from machdr.agent.config import default
    from machdr.agent.drivers import open_driver
    from machdr.shared import machine as machines
    cfg, out = default(), []
    cfg = cfg.model_copy(update={"excitation": cfg.excitation.model_copy(update={"plot_rate_hz": 0.0})})
    for i, mid in enumerate(ids):
        mach = machines.load(write_machine(d, mid))
        ax = AXES[i % len(AXES)]
        drv = open_driver("sim", mach, cfg, seed=i)
        try:
            plan = cap.plan_capture(mach, ax, ["velocity", "position"], cfg, drv.read_gains(ax),
                                    drv.read_state(ax).position, duration_s=1.0, machine_id=mid)
            plan.check()
            res = cap.run(drv, plan, d / "recorded" / mid, driver_name="sim")
        finally:
            drv.close()
        out.append((mid, ax, res.path, res))
    return out


def queue_jobs(store, data: Path, caps) -> float:
    """Every capture stored and its job queued, as ingest does; returns when (unix s)."""
    rows = []
    for mid, ax, path, res in caps:
        rel = Path("captures") / mid / ax / path.name
        (data / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, data / rel)
        blob = (data / rel).read_bytes()
        rows.append((res.capture_id, mid, ax, rel, blob, res))
    t0 = time.time()
    for cid, mid, ax, rel, blob, res in rows:
        store.add_capture(cid, mid, ax, ["velocity", "position"], hashlib.sha256(blob).hexdigest(),
                          str(rel), len(blob), False, res.meta.model_dump(mode="json"))
        store.add_job(f"axis:{mid}:{ax}:{cid}", "identify+tune", mid, {"axis": ax})
    return t0


def wait_done(store, n: int, timeout_s: float = 600) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        jobs = store.jobs()
        if len(jobs) == n and all(j["state"] in ("done", "failed") for j in jobs):
            return
        time.sleep(0.2)
    raise RuntimeError(f"{n} jobs not done within {timeout_s:g} s")


def workers_run(d: Path, server, endpoint: str, caps, warm, layout: list[tuple[str, int]]) -> dict:
    """Tune every capture with the processes of ``layout`` ((role, threads) each), after one
    warm-up job per worker thread (numba compiles its kernels once per process)."""
    from machdr.cloud.store import Store
    url = server.create_db()
    ids = [c[0] for c in caps + warm]
    run = d / f"run-{len(list(d.glob('run-*')))}"
    (run / "cloud-data").mkdir(parents=True)
    shutil.copytree(d / "machines", run / "machines")
    store = Store(url)
    procs = {}
    try:
        for i, (role, threads) in enumerate(layout):
            name = f"{role}-{i}"
            procs[name] = start(run, name, cloud_toml(run, name, endpoint, ids, role=role, url=url,
                                                      workers=threads))
        wait_log(run, list(procs), "role ", 60)
        n_warm = sum(t for _, t in layout)
        queue_jobs(store, run / "cloud-data", warm[:n_warm])
        wait_done(store, n_warm)
        time.sleep(0.5)
        c0 = {n: cpu_s(p.pid) for n, p in procs.items()}
        t0 = queue_jobs(store, run / "cloud-data", caps)
        wait_done(store, n_warm + len(caps))
        jobs = [j for j in store.jobs() if j["machine_id"] in {c[0] for c in caps}]
        t1 = max(j["updated_at"] for j in jobs)
        c1 = {n: cpu_s(p.pid) for n, p in procs.items()}
        recs = [r for m in ids for r in store.recommendations(m)]
        failed = sum(j["state"] != "done" for j in jobs)
        recs = [r for r in recs if r["machine_id"] in {c[0] for c in caps}]
    finally:
        stop(procs)
        store.close()
    dt = t1 - t0
    return {"jobs": len(caps), "s": dt, "per_s": len(caps) / dt, "recs": len(recs), "failed": failed,
            "cpu_pct": sum(c1[n] - c0[n] for n in procs) / dt * 100,
            "dup_seq": len(recs) - len({(r["machine_id"], r["seq"]) for r in recs})}


def part_workers(d: Path, server, endpoint: str) -> bool:
    ids = [f"fw{i:03d}" for i in range(N_JOBS + 2)]
    t = time.time()
    allcaps = record(d, ids)
    caps, warm = allcaps[:N_JOBS], allcaps[N_JOBS:]
    print(f"1. workers: {N_JOBS} captures (1 s, one axis of its own machine) recorded in "
          f"{time.time() - t:.1f} s; each layout tunes all of them from the queue")
    layouts = [("one process --role all, 2 threads (today)", [("all", 2)]),
               ("one --role worker process, 1 thread", [("worker", 1)]),
               ("two --role worker processes, 1 thread each", [("worker", 1), ("worker", 1)])]
    res = {}
    for label, layout in layouts:
        r = res[label] = workers_run(d, server, endpoint, caps, warm, layout)
        r["per_cpu_s"] = r["per_s"] / (r["cpu_pct"] / 100)
        print(f"   {label}: {r['jobs']} jobs in {r['s']:.1f} s = {r['per_s']:.2f} captures/s "
              f"({1 / r['per_s']:.2f} s each); CPU {r['cpu_pct']:.0f} % of a core = "
              f"{r['per_cpu_s']:.2f} captures per CPU-second; {r['recs']} recommendations, "
              f"{r['failed']} failed, {r['dup_seq']} duplicate seqs")
    today, one, two = (res[label]["per_s"] for label, _ in layouts)
    ratio = two / one
    ok = ratio >= 1.7 and all(r["recs"] == N_JOBS and r["dup_seq"] == 0 for r in res.values())
    print(f"   two worker processes / one: {ratio:.2f}x (target >= 1.7x: {'met' if ratio >= 1.7 else 'MISSED'});"
          f" two worker processes / one process with 2 threads (today): {two / today:.2f}x")
    eff = res[layouts[2][0]]["per_cpu_s"] / res[layouts[1][0]]["per_cpu_s"]
    print(f"   per CPU-second, two worker processes / one: {eff:.2f}x (below 1: they share something; "
          f"near 1: the ratio above is the CPU the machine gave them)")
    return ok


# --- 2. monitoring -------------------------------------------------------------------------------

def monitoring_run(d: Path, label: str, server, fleet: bool) -> dict:
    """100 machines streaming while their captures arrive at 3.3/s into one layout."""
    ids = [f"fm{i:03d}" for i in range(N_MACHINES)]
    run = d / ("mon-fleet" if fleet else "mon-one")
    (run / "cloud-data").mkdir(parents=True)
    for mid in ids:
        write_machine(run, mid)
    ep = f"tcp/127.0.0.1:{free_port()}"
    url = server.create_db() if fleet else None
    metered = cloud_toml(run, "cloud", ep, ids, role="monitor" if fleet else "all", url=url, workers=2)
    phases = [{"name": label, "machines": None, "start_s": 0.0, "duration_s": PHASE_S,
               "rate_hz": RATE_HZ, "block_n": BLOCK_N, "mode": "template", "grace_s": 1.0}]
    spec_caps = {"axis": {m: AXES[i % 5] for i, m in enumerate(ids)},
                 "at_s": {m: [1.0 + SPREAD_S * i / N_MACHINES] for i, m in enumerate(ids)},
                 "duration_s": 1.0, "plot_rate_hz": 0.0, "resend_s": 5.0, "deadline_s": PHASE_S + DRAIN_S}
    offsets = {m: i / N_MACHINES for i, m in enumerate(ids)}
    recs: list[tuple[str, float]] = []
    procs: dict = {}
    with zconf.router([ep]) as router:
        sub = router.declare_subscriber(topics.recommendations("*"), lambda s: recs.append(
            (str(s.key_expr).split("/")[1], time.time())))
        cloud = Child("cloud", {"workdir": str(run), "config": str(metered)}, run, "cloud")
        kids = []
        try:
            if fleet:
                for name, role, threads in (("ingest", "ingest", 2), ("worker-1", "worker", 1),
                                            ("worker-2", "worker", 1)):
                    procs[name] = start(run, name, cloud_toml(run, name, ep, ids, role=role, url=url,
                                                              workers=threads))
                wait_log(run, list(procs), "role ", 60)
            cloud.expect("ready", 60)
            kids = [Child("machines", {"endpoint": ep, "workdir": str(run), "machines": ids[j::PROCS],
                                       "phases": phases, "captures": spec_caps, "status_period_s": 2.0,
                                       "offsets": offsets}, run, f"fleet{j}") for j in range(PROCS)]
            for k in kids:
                k.expect("ready", 180)
            time.sleep(1.0)
            pids = {"monitor" if fleet else "cloud": cloud.pid, **{n: p.pid for n, p in procs.items()},
                    "router+bench": "self", **{f"machines{j}": k.pid for j, k in enumerate(kids)}}
            c0 = {n: cpu_s(p) for n, p in pids.items()}
            t0 = time.time() + 0.5
            for k in kids:
                k.send(f"go {t0!r}")
            results = [k.expect("result", PHASE_S + DRAIN_S + 90) for k in kids]
            t_end = time.time()
            c1 = {n: cpu_s(p) for n, p in pids.items()}
            end = time.time() + DRAIN_S
            while len({m for m, _ in recs}) < N_MACHINES and time.time() < end:
                time.sleep(0.5)
        finally:
            for k in kids:
                k.stop()
            cloud.stop()
            stop(procs)
            sub.undeclare()
    arr, side = load_meter(run)
    sent = {f"{mid}/{ax}": n for r in results for mid, ph in r["sent"].items()
            for ax, n in ph.get("0", {}).items()}
    st = monitor_stats(arr, side["keys"], sent, 0)
    ups = [u for r in results for u in r["uploads"]]
    acked = [u for u in ups if u.get("status") in ("stored", "duplicate")]
    return {"stats": st, "uploads": len(ups), "acked": len(acked), "tuned": len({m for m, _ in recs}),
            "cpu_pct": {n: (c1[n] - c0[n]) / (t_end - t0) * 100 for n in pids},
            "ack_s": pct([u["t_acked"] - u["t_sent"] for u in acked])}


def part_monitoring(d: Path, server) -> bool:
    rate = N_MACHINES * len(AXES) * RATE_HZ / BLOCK_N
    print(f"2. monitoring: {N_MACHINES} machines at {RATE_HZ:.0f} Hz per axis ({rate:,.0f} blocks/s) for "
          f"{PHASE_S:.0f} s while {N_MACHINES} captures arrive over {SPREAD_S:.0f} s")
    ok = True
    out = {}
    for label, fleet in (("one process --role all, SQLite (today)", False),
                         ("fleet: monitor | ingest | 2 workers, PostgreSQL", True)):
        r = out[label] = monitoring_run(d, label, server, fleet)
        st = r["stats"]
        lost = st["lost_by_count"]
        frac = lost / max(st["sent"], 1)
        print(f"   {label}: sent {st['sent']}, received {st['unique']}, lost {lost} ({frac:.1%}); "
              f"latency put -> monitor ms p50 {st['lat_put_ms'][0]:.1f} p99 {st['lat_put_ms'][2]:.1f}")
        print(f"      captures: {r['uploads']} sent, {r['acked']} acked (ack s p50 {r['ack_s'][0]:.2f}, "
              f"max {r['ack_s'][3]:.2f}), {r['tuned']} machines tuned; CPU %: "
              + ", ".join(f"{n} {v:.0f}" for n, v in r["cpu_pct"].items()))
        if fleet:
            target = lost == 0 and r["tuned"] == N_MACHINES
            print(f"      target (0 monitoring blocks lost, every capture tuned): {'met' if target else 'MISSED'}")
            ok &= target
    return ok


def main() -> bool:
    print("load average (1, 5, 15 min) at the start: " + ", ".join(f"{x:.1f}" for x in os.getloadavg())
          + f" on {os.cpu_count()} cores (other work on the machine skews the ratios)")
    with workdir("bench-fleet") as d, _pg.start() as server:
        ep = f"tcp/127.0.0.1:{free_port()}"
        with zconf.router([ep]):
            ok = part_workers(d, server, ep)
        ok &= part_monitoring(d, server)
        return ok


if __name__ == "__main__":
    raise SystemExit(0 if main() else 1)
