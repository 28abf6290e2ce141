"""Load: 100 machines capture once and stream monitoring at 100 Hz per axis into one cloud; then
where one cloud process saturates.

    python -m bench load

Real processes on 127.0.0.1: a Zenoh router in this process, the cloud daemon
(``cloud.service.build``, 2 workers, every machine configured with its own copy of the mcu5x file
so it identifies and tunes it) in a child process, and 100 machines as Zenoh client sessions in
4 child processes (liveliness token, status every 2 s, one advanced publisher per axis as the
agent's ``Monitor``; machine i's blocks are offset by i/100 of a block: independent machines are
not in phase). Before the clock starts each machine records a real 1 s velocity + position capture
of one axis (X, Y, Z, A, C in turn) with the simulator and spools it; at its time it uploads
through the agent's ``publish.flush`` and, like the agent daemon, flushes again every 5 s until
acknowledged. This process subscribes to ``machdr/*/recommendation/*``.

Program (seconds from the start), monitoring at 100 Hz per axis in 10-sample blocks (the
agent's default ``monitor_block_s`` of 0.1 s: 50 msg/s per machine):

1. ``steps``: monitoring only, 25, 50 and 75 machines, 10 s each (each includes one history
   summary) — where monitoring alone starts to lose.
2. ``issue``: all 100 machines stream; the 100 captures arrive spread over ``SPREAD_S`` (3.3/s,
   more than one cloud tunes: the queue shows its capacity) — every one must be ingested and
   tuned (waited for at most ``DRAIN_S`` after the program).

Reported: throughput, end-to-end latency (capture sent → recommendation received here), the ack
latency (sent → ingested and acknowledged), monitoring loss and latency per step, CPU per
process, the cloud's memory (RSS sampled every second) and its event-loop time in history writes.
Target: every capture ingested and tuned, and no monitoring loss in the issue phase.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from machdr.shared import topics, zconf

from ._fleet import (AXES, Child, cpu_s, free_port, load_meter, monitor_stats, pct, rss_mb,
                     workdir, write_cloud)

N_MACHINES, PROCS = 100, 4
STEPS = [25, 50, 75]     # machines streaming in the monitoring-only steps before the issue phase
STEP_S = 10.0            # one history summary (every 10 s by default) falls in each step
SPREAD_S = 30.0          # the 100 captures arrive over 30 s (3.3/s)
ISSUE_S = 65.0           # the issue phase lasts this long (arrivals + the queue draining)
DRAIN_S = 20.0           # then wait at most this long for the last recommendations
RATE_HZ, BLOCK_N = 100.0, 10


def program(ids: list[str]) -> tuple[list[dict], list[tuple[str, float, float, int]]]:
    """Monitoring phases for the fleets and (name, start, end, machines) windows for the report."""
    phases, t = [], 0.0
    for n in STEPS:
        phases.append({"name": f"step: {n} machines", "machines": ids[:n], "start_s": t,
                       "duration_s": STEP_S})
        t += STEP_S
    phases.append({"name": f"issue: {len(ids)} machines + {len(ids)} captures", "machines": None,
                   "start_s": t, "duration_s": ISSUE_S})
    for p in phases:
        p.update(rate_hz=RATE_HZ, block_n=BLOCK_N, mode="template", grace_s=1.0)
    return phases, [(p["name"], p["start_s"], p["start_s"] + p["duration_s"],
                     len(p["machines"] or ids)) for p in phases]


class Sampler:
    """Every second: RSS of the cloud and CPU seconds of every process (bounded by ``stop``)."""

    def __init__(self, pids: dict):
        self.pids, self.rows, self._stop = pids, [], threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)

    def _cpu(self, p):
        return sum(cpu_s(x) for x in p) if isinstance(p, list) else cpu_s(p)

    def _run(self):
        while not self._stop.wait(1.0):
            self.rows.append((time.time(), rss_mb(self.pids["cloud"]),
                              rss_mb(self.pids["cloud"], "RssAnon"),
                              {n: self._cpu(p) for n, p in self.pids.items()}))

    def cpu(self, t0: float, t1: float) -> dict:
        rows = [r for r in self.rows if t0 <= r[0] <= t1]
        if len(rows) < 2:
            return {}
        dt = rows[-1][0] - rows[0][0]
        return {n: (rows[-1][3][n] - rows[0][3][n]) / dt * 100 for n in self.pids}

    def __enter__(self):
        self.t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self.t.join(3)


def main() -> bool:
    ids = [f"ld{i:03d}" for i in range(N_MACHINES)]
    phases, windows = program(ids)
    total_s = phases[-1]["start_s"] + phases[-1]["duration_s"]
    t_caps = phases[-1]["start_s"] + 1.0
    with workdir("bench-load") as d:
        ep = f"tcp/127.0.0.1:{free_port()}"
        cfg = write_cloud(d, ep, ids, workers=2)
        spec_caps = {"axis": {m: AXES[i % 5] for i, m in enumerate(ids)},
                     "at_s": {m: [t_caps + SPREAD_S * i / N_MACHINES] for i, m in enumerate(ids)},
                     "duration_s": 1.0, "plot_rate_hz": 0.0, "resend_s": 5.0, "deadline_s": total_s}
        print(f"{N_MACHINES} machines in {PROCS} processes, one cloud (2 workers), router here on "
              f"{ep}; program {total_s:.0f} s")
        # independent machines are not in phase: machine i's blocks end i/N of a block later
        offsets = {m: i / N_MACHINES for i, m in enumerate(ids)}
        recs: list[tuple[str, float]] = []
        with zconf.router([ep]) as router:
            sub = router.declare_subscriber(topics.recommendations("*"), lambda s: recs.append(
                (str(s.key_expr).split("/")[1], time.time())))
            cloud = Child("cloud", {"workdir": str(d), "config": str(cfg)}, d, "cloud")
            kids = []
            try:
                cloud.expect("ready", 60)
                t_setup = time.time()
                kids = [Child("machines", {"endpoint": ep, "workdir": str(d), "machines": ids[j::PROCS],
                                           "phases": phases, "captures": spec_caps,
                                           "status_period_s": 2.0, "offsets": offsets}, d, f"fleet{j}")
                        for j in range(PROCS)]
                for k in kids:
                    k.expect("ready", 120)
                print(f"  setup: {len(ids)} sessions, {len(ids)} captures recorded and spooled "
                      f"in {time.time() - t_setup:.1f} s")
                time.sleep(1.0)
                t0 = time.time() + 0.5
                for k in kids:
                    k.send(f"go {t0!r}")
                pids = {"cloud": cloud.pid, "router+bench": "self", "machines": [k.pid for k in kids]}
                with Sampler(pids) as smp:
                    results = [k.expect("result", total_s + 60) for k in kids]
                    end = time.time() + DRAIN_S   # bounded wait for the last recommendations
                    while len({m for m, _ in recs}) < N_MACHINES and time.time() < end:
                        time.sleep(0.5)
                    time.sleep(1.0)
                rss_end = rss_mb(cloud.pid)
            finally:
                for k in kids:
                    k.stop()
                rc = cloud.stop()
                sub.undeclare()
        arr, side = load_meter(d)
        return analyse(results, recs, arr, side, smp, t0, windows, rc, rss_end, cloud)


def analyse(results, recs, arr, side, smp, t0, windows, rc, rss_end, cloud) -> bool:
    ok = rc == 0
    if rc != 0:
        print(f"  cloud exited {rc}:\n{cloud.tail()}")
    ups = [u for r in results for u in r["uploads"]]
    by_m: dict[str, list[float]] = {}
    for m, t in recs:
        by_m.setdefault(m, []).append(t)
    print("  captures (sent → acked by the cloud → recommendation received here):")
    issue_end = t0 + windows[-1][2]
    acked = [x for x in ups if x.get("status") in ("stored", "duplicate")]
    ack = [x["t_acked"] - x["t_sent"] for x in acked]
    t_rec = []          # (sent, first recommendation for that machine after it)
    for x in acked:
        later = [t for t in by_m.get(x["machine"], []) if t > x["t_sent"]]
        if later:
            t_rec.append((x["t_sent"], min(later)))
    e2e = [r - s for s, r in t_rec]
    recs_t = sorted(r for _, r in t_rec)
    tuned, in_phase = len(t_rec), sum(1 for r in recs_t if r <= issue_end)
    t_first = min((x["t_sent"] for x in ups), default=math.nan)
    t_ack_last = max((x["t_acked"] for x in acked), default=math.nan)
    service = (len(recs_t) - 1) / (recs_t[-1] - recs_t[0]) if len(recs_t) > 1 else math.nan
    resent = sum(x["attempts"] - 1 for x in ups)
    a, e = pct(ack), pct(e2e)
    print(f"    {N_MACHINES} captures over {SPREAD_S:.0f} s: {len(ups)} sent, {len(acked)} acked, "
          f"{tuned} tuned ({in_phase} within the issue phase); {resent} re-sends")
    print(f"      ingest {len(acked) / (t_ack_last - t_first):.2f} captures/s (first sent → last "
          f"acked); tune {service:.2f} tunes/s (first → last recommendation)")
    print(f"      ack s: p50 {a[0]:.2f} p90 {a[1]:.2f} max {a[3]:.2f};  "
          f"end to end s: p50 {e[0]:.2f} p90 {e[1]:.2f} p99 {e[2]:.2f} max {e[3]:.2f}")
    target = len(acked) == len(ups) == N_MACHINES and tuned == N_MACHINES
    ok &= target
    print(f"      target (all {N_MACHINES} ingested and tuned): {'met' if target else 'MISSED'}")
    print("  monitoring at the cloud, per phase:")
    for i, (name, a_s, b_s, n_active) in enumerate(windows):
        sent = {f"{mid}/{ax}": n for r in results for mid, ph in r["sent"].items()
                for ax, n in ph.get(str(i), {}).items()}
        st = monitor_stats(arr, side["keys"], sent, i)
        dur = b_s - a_s
        sched = n_active * len(AXES) * int(round(dur * RATE_HZ / BLOCK_N))
        lp, le = st["lat_put_ms"], st["lat_end_ms"]
        cpu = smp.cpu(t0 + a_s, t0 + b_s)
        print(f"    {name}: scheduled {sched}, sent {st['sent']}, received {st['unique']} "
              f"({st['unique'] / dur:,.0f} msg/s); lost {st['lost_by_count']} "
              f"({st['missing_by_seq']} by seq in {st['gap_runs']} gaps)")
        print(f"      latency put → cloud ms p50 {lp[0]:.1f} p99 {lp[2]:.1f} max {lp[3]:.1f}; "
              f"block end → cloud p99 {le[2]:.1f}; CPU %: "
              + ", ".join(f"{n} {v:.0f}" for n, v in cpu.items()))
        if i == len(windows) - 1:   # the issue's target is every capture tuned; this is the
            # saturation finding: where one cloud process starts dropping monitoring
            frac = st["lost_by_count"] / max(sched, 1)
            verdict = "keeps up" if frac == 0 else f"drops {frac:.0%} of the monitoring"
            print(f"      saturation: one cloud process {verdict} "
                  "while it ingests and tunes (docs/performance.md: next steps)")
    rss = [r[1] for r in smp.rows]
    anon = [r[2] for r in smp.rows]
    summ = np.array([s[1] for s in side["summaries"]]) * 1e3
    print(f"  cloud memory: RSS peak {max(rss):.0f} MB (private {max(anon):.0f}), at the end "
          f"{rss_end:.0f} MB; monitor blocks refused {side['unparsed']}")
    if summ.size:
        print(f"  cloud event loop in AgentWatch._summarise (history writes): {summ.size} runs, "
              f"p50 {np.percentile(summ, 50):.0f} ms, max {summ.max():.0f} ms")
    print("  cloud threads CPU s: " + ", ".join(f"{k} {v:.1f}" for k, v in list(side["threads"].items())[:6]))
    return ok


if __name__ == "__main__":
    raise SystemExit(0 if main() else 1)
