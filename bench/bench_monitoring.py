"""Sustained monitoring: 20 machines × 5 axes at 1 kHz through one router to the cloud, no loss.

    python -m bench monitoring

Real processes on 127.0.0.1: a Zenoh router in this process, the cloud daemon
(``cloud.service.build``) as a client of it in a child process, and the machines as Zenoh client
sessions (one per machine, as one agent each) spread over 4 child processes. Each machine
publishes, like ``agent.monitoring.Monitor``, one MonitorBlock of 100 samples per axis every 0.1 s
(1 kHz per axis) through an advanced publisher, paced against the wall clock, plus a liveliness
token and a status every 2 s. Everything is measured in the cloud process, on the blocks its
``AgentWatch`` parsed: loss (missing seq per (machine, axis), and sent − received), latency from
the block's end (its last sample, t0_s + n/rate) and from the ``put`` call (time in the attachment)
to the cloud's callback, and the callback's own time. One host, so the clocks agree.

Runs, same router and cloud: 1 machine (baseline), 20 machines (the target), and 20 machines with
one message per sample (same samples/s, 100× the messages: why blocks). Target: the 20-machine
run sends every scheduled block and loses none.
"""

from __future__ import annotations

import time
from pathlib import Path

from machdr.shared import zconf

from ._fleet import (AXES, Child, cpu_s, free_port, load_meter, monitor_stats, rss_mb, workdir,
                     write_cloud)

RATE_HZ, BLOCK_N = 1000.0, 100
PROCS = 4
RUNS = [  # name, machines, samples per message, seconds
    ("1 machine, 100-sample blocks", 1, BLOCK_N, 6.0),
    ("20 machines, 100-sample blocks", 20, BLOCK_N, 12.0),
    ("20 machines, 1 message per sample", 20, 1, 5.0),
]


def run_fleet(d: Path, ep: str, tag: str, n_machines: int, block_n: int, duration_s: float,
              watch: dict[str, int]) -> dict:
    """Start the machines, let them stream ``duration_s``, return what they sent and CPU used."""
    ids = [f"{tag}-m{i:03d}" for i in range(n_machines)]
    groups = [ids[i::PROCS] for i in range(min(PROCS, n_machines))]
    phase = {"start_s": 0.0, "duration_s": duration_s, "rate_hz": RATE_HZ, "block_n": block_n,
             "mode": "model", "grace_s": 2.0}
    kids = [Child("machines", {"endpoint": ep, "workdir": str(d), "machines": g, "phases": [phase],
                               "status_period_s": 2.0}, d, f"{tag}-fleet{j}")
            for j, g in enumerate(groups)]
    try:
        for k in kids:
            k.expect("ready", 60)
        time.sleep(1.0)   # declarations reach the router and the cloud
        t0 = time.time() + 0.5
        for k in kids:
            k.send(f"go {t0!r}")
        time.sleep(max(0.0, t0 - time.time()))
        pids = {"cloud": watch["cloud"], "router+bench": "self", "machines": [k.pid for k in kids]}
        c0 = {n: _cpu(p) for n, p in pids.items()}
        results = [k.expect("result", duration_s + 30) for k in kids]
        wall = time.time() - t0
        c1 = {n: _cpu(p) for n, p in pids.items()}
        time.sleep(1.0)   # the last blocks are in flight
    finally:
        for k in kids:
            k.stop()
    sent = {f"{mid}/{ax}": n for r in results for mid, ph in r["sent"].items()
            for ax, n in ph["0"].items()}
    return {"sent": sent, "scheduled": n_machines * len(AXES) * int(round(duration_s * RATE_HZ / block_n)),
            "wall_s": wall, "cpu": {n: (c1[n] - c0[n]) / wall * 100 for n in c0},
            "lag_ms": [r["lag_ms"]["0"] for r in results], "duration_s": duration_s,
            "cloud_rss_mb": rss_mb(watch["cloud"]), "cloud_anon_mb": rss_mb(watch["cloud"], "RssAnon")}


def _cpu(p) -> float:
    return sum(cpu_s(x) for x in p) if isinstance(p, list) else cpu_s(p)


def report(name: str, r: dict, st: dict) -> None:
    dur = r["duration_s"]
    l_end, l_put, h = st["lat_end_ms"], st["lat_put_ms"], st["handle_us"]
    lag = max(x[3] for x in r["lag_ms"])
    print(f"  {name}")
    print(f"    messages: scheduled {r['scheduled']}, sent {st['sent']}, received {st['unique']} "
          f"({st['unique'] / dur:,.0f} msg/s, {st['samples'] / dur:,.0f} samples/s)")
    print(f"    loss: {st['missing_by_seq']} missing by seq in {st['gap_runs']} gaps, "
          f"{st['lost_by_count']} by count, {st['duplicates']} duplicates")
    print(f"    latency block end → cloud ms: p50 {l_end[0]:.2f}  p90 {l_end[1]:.2f}  "
          f"p99 {l_end[2]:.2f}  max {l_end[3]:.2f}")
    print(f"    latency put → cloud ms:       p50 {l_put[0]:.2f}  p90 {l_put[1]:.2f}  "
          f"p99 {l_put[2]:.2f}  max {l_put[3]:.2f}   (publisher lag max {lag:.1f} ms)")
    print(f"    cloud callback µs: p50 {h[0]:.0f}  p99 {h[2]:.0f};  cloud RSS after "
          f"{r['cloud_rss_mb']:.0f} MB ({r['cloud_anon_mb']:.0f} private);  CPU % of one core: "
          + ", ".join(f"{n} {v:.0f}" for n, v in r["cpu"].items()))


def main() -> bool:
    with workdir("bench-monitoring") as d:
        td = str(d)
        ep = f"tcp/127.0.0.1:{free_port()}"
        print(f"router in this process on {ep}; cloud and {PROCS} machine processes as clients; "
              f"{RATE_HZ:.0f} Hz per axis, 5 axes per machine")
        out = []
        with zconf.router([ep]):
            cloud = Child("cloud", {"workdir": td, "config": str(write_cloud(d, ep, summary_s=1.0))},
                          d, "cloud")
            try:
                cloud.expect("ready", 60)
                for i, (name, n, block_n, dur) in enumerate(RUNS):
                    out.append((name, run_fleet(d, ep, f"r{i}", n, block_n, dur, {"cloud": cloud.pid})))
                rss = rss_mb(cloud.pid)
            finally:
                rc = cloud.stop()
        if rc != 0:
            print(f"  cloud exited {rc}:\n{cloud.tail()}")
        arr, side = load_meter(d)
        print(f"  cloud: RSS {rss:.0f} MB at the end, {side['unparsed']} blocks refused, "
              f"history summaries {len(side['summaries'])} "
              f"(max {max((s[1] for s in side['summaries']), default=0) * 1e3:.1f} ms on the loop)")
        ok = rc == 0
        for name, r in out:
            st = monitor_stats(arr, side["keys"], r["sent"], 0)
            report(name, r, st)
            if name.startswith("20 machines, 100"):
                target = st["sent"] == r["scheduled"] and st["lost_by_count"] == 0 \
                    and st["missing_by_seq"] == 0
                print(f"    target (every scheduled block sent, none lost): "
                      f"{'met' if target else 'MISSED'}")
                ok &= target
        return ok


if __name__ == "__main__":
    raise SystemExit(0 if main() else 1)
