"""Engine benchmark: identification accuracy and speed, tuning optimality and speed, baselines.

    python -m bench engine

Captures of every mcu5x axis are recorded with the simulated TNC640 (realism on: quantisation,
noise, Coulomb friction) through the agent's planner (auto amplitude), written to MCAP, read back
and identified; the machine is then tuned and synchronised. Baselines in the same run: the paper's
PSO settings for identification (35 particles × 4000 iterations, one axis, extrapolated), a
per-candidate python-control implementation of the same tuning search (a subset timed and
extrapolated), and a dense brute-force grid for the attainable common bandwidth.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from machdr.shared import capturefile, machine as machines, margins, model
from machdr.shared.gains import GainArray
from machdr.shared.model import Drive

TARGET = {"je_bm_pct": 1.0, "groups_pct": 2.0, "bw_pct": 1.0, "wall_s": 1.0}


def record(m, out: Path, realism: bool = True, seed: int = 7) -> list[Path]:
    """Velocity- and position-loop captures of every axis, one MCAP file per axis."""
    from machdr.agent.capture import plan_capture, run
    from machdr.agent.config import AgentConfig
    from machdr.simulator.tnc640 import SimulatedTNC640
    cfg, paths = AgentConfig(), []
    with SimulatedTNC640(m, realism=realism, seed=seed) as sim:
        for n in m.axes:
            plan = plan_capture(m, n, ["velocity", "position"], cfg, sim.read_gains(n),
                                sim.read_state(n).position)
            paths.append(run(sim, plan, out).path)
    return paths


def truth(ax) -> dict:
    p, r2 = ax.plant, ax.r_m_rad ** 2
    if ax.kind != "linear":
        return {"je": p.jm, "be": p.bm}
    return {"je": p.jm + p.mt * r2, "be": p.bm + p.ct * r2, "k_mt": p.k / p.mt,
            "ct_mt": p.ct / p.mt, "k": p.k, "ct": p.ct}


def errors_pct(model_doc: dict, ax) -> dict:
    t = truth(ax)
    got = {"je": model_doc["effective"]["jm"], "be": model_doc["effective"]["bm"]}
    if model_doc["groups"]:
        got.update(k_mt=model_doc["groups"]["k_mt"], ct_mt=model_doc["groups"]["ct_mt"])
    if model_doc["mt_source"] == "given":
        got.update(k=model_doc["params"]["k"], ct=model_doc["params"]["ct"])
    return {k: 100 * (got[k] - t[k]) / t[k] for k in got if t.get(k)}


def brute_force(d: Drive, box, lim, n_vel: int = 60, iters: int = 24) -> float:
    """Best position bandwidth over a dense (Kvp, Kvi) grid, each with its largest feasible Kpp
    found by bisection (not the engine's closed form: the shared margins metrics at every step).

    Assumes feasibility falls monotonically with Kpp (margins, peak and BWvel/BWpos all get worse
    as Kpp grows), which holds on these plants; the bisection makes Kpp exact to ~1e-6.
    """
    w = 2 * math.pi * np.geomspace(0.2, 4000.0, 600)
    kvp, kvi = (a.ravel() for a in np.meshgrid(np.geomspace(*box.kvp, n_vel),
                                                 np.geomspace(*box.kvi, n_vel), indexing="ij"))
    gv = GainArray(1.0, kvp, kvi)
    vel = margins.metrics_from(lambda x: model.response(d, gv, "velocity", False, x),
                               lambda x: model.response(d, gv, "velocity", True, x), w,
                               np.ones(kvp.shape, bool))
    ok_v = ((vel.peak_db <= lim.vel_peak_db + 2e-3) & (vel.gm_db >= lim.vel_gm_db - 0.01)
            & (vel.pm_deg >= lim.vel_pm_deg - 0.05))
    kvp, kvi, bwv = kvp[ok_v], kvi[ok_v], vel.bw_hz[ok_v]
    if not kvp.size:
        return 0.0

    def pos(k):
        g = GainArray(k, kvp, kvi)
        m = margins.metrics_from(lambda x: model.response(d, g, "position", False, x),
                                 lambda x: model.response(d, g, "position", True, x), w,
                                 np.ones(kvp.shape, bool))
        ok = ((m.peak_db <= lim.pos_peak_db + 2e-3) & (m.gm_db >= lim.pos_gm_db - 0.01)
              & (m.pm_deg >= lim.pos_pm_deg - 0.05) & (bwv / m.bw_hz >= lim.bw_ratio - 1e-3))
        return ok, m.bw_hz

    lo = np.full(kvp.shape, math.log(box.kpp[0]))
    hi = np.full(kvp.shape, math.log(box.kpp[1]))
    ok_lo, _ = pos(np.exp(lo))
    ok_hi, _ = pos(np.exp(hi))
    lo = np.where(ok_hi, hi, lo)
    for _ in range(iters):                      # largest feasible log Kpp per candidate
        mid = 0.5 * (lo + hi)
        ok, _ = pos(np.exp(mid))
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    ok, bw = pos(np.exp(lo))
    ok &= ok_lo
    return float(np.nanmax(bw[ok])) if np.any(ok) else 0.0


def control_per_candidate(d: Drive, n: int = 20) -> float:
    """Seconds per candidate of a straightforward python-control evaluation (build the loops,
    margins of both, peaks on a 400-point response, bandwidth)."""
    import control as ct

    from machdr.cloud.crosscheck import control_loops
    w = 2 * math.pi * np.geomspace(0.2, 4000.0, 400)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(n):
        g = GainArray(float(rng.uniform(20, 100)), float(rng.uniform(5, 20)), float(rng.uniform(300, 2000)))
        lv, lp = control_loops(d, g)
        for L in (lv, lp):
            ct.stability_margins(L)
            T = ct.feedback(L, 1)
            np.abs(ct.frequency_response(T, w).magnitude).max()
            ct.bandwidth(T)
    return (time.perf_counter() - t0) / n


RUNS = 5


def main() -> bool:
    from machdr.cloud import engine, tune
    from machdr.cloud.identification import Identification
    ok = True
    m = machines.load("mcu5x")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        paths = record(m, Path(tmp))
        t_rec = time.perf_counter() - t0
        t0 = time.perf_counter()
        caps = [capturefile.read(p) for p in paths]
        t_read = time.perf_counter() - t0
    print(f"captures: {len(paths)} files recorded in {t_rec:.2f} s, read in {t_read:.2f} s "
          "(not counted below)")

    # --- identification quality ---------------------------------------------------------------
    engine.identify_captures(m, caps, refused=[])            # warm-up (imports, caches)
    for label, mt in (("Mt unknown", None),
                      ("Mt given", {n: a.plant.mt for n, a in m.axes.items() if a.kind == "linear"})):
        refused: list = []
        models = engine.identify_captures(m, caps, mt, refused=refused)
        print(f"identification, {label}:")
        for x in models:
            e = errors_pct(x.as_dict(), m.axes[x.axis])
            print(f"  {x.axis} ({x.kind}, mt {x.mt_source}): " +
                  ", ".join(f"{k} {v:+.2f} %" for k, v in e.items()) +
                  f"; fit {x.fit_error:.3f}, coherence {x.coherence_mean:.2f}")
            if x.kind == "linear":
                for k, v in e.items():
                    lim = TARGET["je_bm_pct"] if k in ("je", "be") else TARGET["groups_pct"]
                    if abs(v) > lim:
                        print(f"    TARGET MISSED: {x.axis} {k} {v:+.2f} % (target ±{lim} %)")
                        ok = False
        for a, exc in refused:
            print(f"  {a}: refused — {exc}")

    # --- speed: identification of all axes + synchronised tuning, p-pi and full, interleaved ----
    times: dict[str, list] = {"p-pi": [], "full": []}
    for _ in range(RUNS):   # the least of several runs: what the code costs on a quiet host
        for structure in times:
            t0 = time.perf_counter()
            refused = []
            models = engine.identify_captures(m, caps, refused=refused)
            t1 = time.perf_counter()
            got = {x.axis for x in models}
            models += [Identification(axis=n, kind=a.kind, params={"jm": a.plant.jm, "bm": a.plant.bm},
                                      stderr={}, fit_error=0.0, coherence_mean=1.0, gains=a.gains)
                       for n, a in m.axes.items() if n not in got and a.kind == "rotary"]
            engine.tune_machine(m, models, verify=False, circle=False, structure=structure)
            t2 = time.perf_counter()
            times[structure].append((t1 - t0, t2 - t1, t2 - t0))
    for structure, runs in times.items():
        ti, tt, tw = min(runs, key=lambda x: x[2])
        median = sorted(x[2] for x in runs)[len(runs) // 2]
        print(f"wall, structure {structure}: identification {ti:.3f} s + tuning {tt:.3f} s = {tw:.3f} s "
              f"(best of {RUNS}, median {median:.3f} s; target < {TARGET['wall_s']} s; refused axes "
              "tuned on the machine plant)")
        if tw > TARGET["wall_s"]:
            print(f"  TARGET MISSED: wall time ({structure})")
            ok = False
    tt = min(times["p-pi"], key=lambda x: x[2])[1]

    # --- baseline: the paper's PSO settings for identification (one axis) ----------------------
    lin = [c for c in caps if c.meta.axis == "X"]
    t0 = time.perf_counter()
    px = engine.identify_captures(m, lin, solver="pso")[0]
    t_pso = time.perf_counter() - t0
    t0 = time.perf_counter()
    lx = engine.identify_captures(m, lin)[0]
    t_lsq = time.perf_counter() - t0
    print(f"identification of X: lsq {t_lsq:.3f} s, paper's PSO (35 × 4000 per stage) {t_pso:.2f} s "
          f"→ {t_pso / t_lsq:.0f}× ; cost ratio (fit error) PSO/lsq "
          f"{px.fit_error / lx.fit_error:.3f}; X errors PSO: " +
          ", ".join(f"{k} {v:+.2f} %" for k, v in errors_pct(px.as_dict(), m.axes['X']).items()))

    # --- tuning optimality against a dense brute-force grid (machine plant) -------------------
    doc = engine.tune_machine(m, None, verify=True, circle=False).model_dump(mode="json")
    plants = {n: Drive.from_axis(ax) for n, ax in m.axes.items()}
    bests, evals = {}, 0
    t0 = time.perf_counter()
    for n, ax in m.axes.items():
        d = plants[n]
        t = m.tuning_for(n)
        box = tune.Box.of(ax, t)
        at = tune.tune_axis(d, box, tune.Constraints.from_tuning(t))
        evals += at.evaluations
        bests[n] = (at.best().bw_hz, brute_force(d, box, at.limits), at.relaxed)
    t_bf = time.perf_counter() - t0
    for n, (ours, bf, rel) in bests.items():
        note = f" (under relaxed {', '.join(r['constraint'] + '=' + str(r['needed']) for r in rel)})" if rel else ""
        print(f"  {n}: engine best BWpos {ours:.3f} Hz, brute force {bf:.3f} Hz, "
              f"{100 * (ours / bf - 1):+.2f} %{note}")
    grp_ours = doc["groups"][0]["bw_hz"]
    grp_bf = min(b for _, b, _ in bests.values())
    print(f"common bandwidth: engine {grp_ours:.3f} Hz, brute force {grp_bf:.3f} Hz "
          f"({100 * (grp_ours / grp_bf - 1):+.2f} %; brute force took {t_bf:.1f} s)")
    if grp_ours < grp_bf * (1 - TARGET["bw_pct"] / 100):
        print("  TARGET MISSED: common bandwidth")
        ok = False
    for a in doc["axes"]:
        broken = [i["constraint"] for i in a["infeasible"]]
        if not a["verified"]["agree"]:
            print(f"  TARGET MISSED: {a['axis']}: python-control disagrees {a['verified']['diff']}")
            ok = False
        print(f"  {a['axis']}: after {a['after']}, reported infeasible {broken or 'none'}, "
              f"python-control agrees: {a['verified']['agree']}")
    two = {a["axis"]: a["methods"]["two-step"]["bw_hz"] for a in doc["axes"]}
    joint = {a["axis"]: a["methods"]["joint"]["bw_hz"] for a in doc["axes"]}
    print("two-step vs joint BWpos (Hz): " +
          ", ".join(f"{n} {two[n]:.2f}/{joint[n]:.2f}" for n in two))

    # --- baseline: per-candidate python-control search -------------------------------------------
    per = control_per_candidate(plants["X"])
    print(f"python-control per candidate: {1e3 * per:.1f} ms; the engine's search evaluated "
          f"{evals} candidates for 5 axes → {per * evals:.1f} s with python-control vs "
          f"{tt:.3f} s here ({per * evals / tt:.0f}×; paper: 200–513 s per machine)")
    return ok


if __name__ == "__main__":
    raise SystemExit(0 if main() else 1)
