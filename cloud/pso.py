"""Population optimisers on a box, the whole population evaluated in one vectorised call.

``cost(X)`` takes an array of shape (P, D) and returns P costs (non-finite costs count as +inf),
so a model written for a population (``machdr.shared.model``) evaluates a swarm per iteration in
one numpy call instead of P Python calls. Both optimisers minimise and never leave the box.

* :func:`pso` — particle swarm optimisation as in the paper (Eq. 5: inertia weight, cognitive and
  social terms), with the inertia decreasing linearly, velocity clamping and optional early stop.
* :func:`de` — differential evolution, rand/1/bin, as a cross-check of the swarm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

Cost = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Result:
    """Best point found, its cost, iterations run and cost evaluations (points) used."""

    x: np.ndarray
    cost: float
    iterations: int
    evaluations: int


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if lo.shape != hi.shape or lo.ndim != 1 or not np.all(hi > lo):
        raise ValueError("bounds must be 1-D arrays of equal length with hi > lo")
    return lo, hi


def _eval(cost: Cost, x: np.ndarray) -> np.ndarray:
    c = np.asarray(cost(x), float).reshape(x.shape[0])
    return np.where(np.isfinite(c), c, np.inf)


def _start(rng, n: int, lo, hi, x0) -> np.ndarray:
    x = lo + rng.random((n, lo.size)) * (hi - lo)
    if x0 is not None:  # seed particles (the paper starts from the current gains)
        seeds = np.atleast_2d(np.asarray(x0, float))[:n]
        x[:seeds.shape[0]] = np.clip(seeds, lo, hi)
    return x


def pso(cost: Cost, lo, hi, *, particles: int = 35, iterations: int = 200, seed: int = 0,
        x0=None, inertia: tuple[float, float] = (0.9, 0.4), c1: float = 1.5, c2: float = 1.5,
        vmax: float = 0.2, stall: int | None = None, rtol: float = 1e-9) -> Result:
    """Minimise ``cost`` over the box [lo, hi] with a particle swarm.

    Parameters
    ----------
    particles, iterations : swarm size and iteration count (paper: 35 and 4000 for identification).
    x0 : optional point(s) the first particles start from.
    inertia : inertia weight w, decreasing linearly from the first to the second value.
    c1, c2 : cognitive and social acceleration constants.
    vmax : velocity limit as a fraction of the box width per dimension.
    stall : stop when the best cost improved by less than ``rtol`` (relative) for this many
        iterations; None runs all iterations.
    """
    lo, hi = _box(lo, hi)
    rng = np.random.default_rng(seed)
    width = hi - lo
    x = _start(rng, particles, lo, hi, x0)
    v = (rng.random(x.shape) - 0.5) * width * vmax
    f = _eval(cost, x)
    pbest, pcost = x.copy(), f.copy()
    g = int(np.argmin(pcost))
    gbest, gcost = pbest[g].copy(), float(pcost[g])
    evals, since, it = particles, 0, 0
    for it in range(1, iterations + 1):
        w = inertia[0] + (inertia[1] - inertia[0]) * (it - 1) / max(iterations - 1, 1)
        r1, r2 = rng.random(x.shape), rng.random(x.shape)
        v = w * v + c1 * r1 * (pbest - x) + c2 * r2 * (gbest - x)
        v = np.clip(v, -vmax * width, vmax * width)
        x = x + v
        out = (x < lo) | (x > hi)
        x = np.clip(x, lo, hi)
        v = np.where(out, -0.5 * v, v)      # bounce off the walls, losing energy
        f = _eval(cost, x)
        evals += particles
        better = f < pcost
        pbest[better], pcost[better] = x[better], f[better]
        g = int(np.argmin(pcost))
        if pcost[g] < gcost - rtol * abs(gcost):
            since = 0
        else:
            since += 1
        if pcost[g] < gcost:
            gbest, gcost = pbest[g].copy(), float(pcost[g])
        if stall is not None and since >= stall:
            break
    return Result(x=gbest, cost=gcost, iterations=it, evaluations=evals)


def de(cost: Cost, lo, hi, *, population: int = 30, generations: int = 200, seed: int = 0,
       x0=None, f: float = 0.7, cr: float = 0.9, stall: int | None = None,
       rtol: float = 1e-9) -> Result:
    """Minimise ``cost`` over [lo, hi] by differential evolution (rand/1/bin, greedy selection)."""
    lo, hi = _box(lo, hi)
    rng = np.random.default_rng(seed)
    n, d = population, lo.size
    x = _start(rng, n, lo, hi, x0)
    c = _eval(cost, x)
    evals, since, gen = n, 0, 0
    best = float(np.min(c))
    for gen in range(1, generations + 1):  # noqa: B007 (gen, after the loop, is the count run)
        idx = np.argsort(rng.random((n, n)), axis=1)
        idx = np.array([row[row != i][:3] for i, row in enumerate(idx)])
        mutant = x[idx[:, 0]] + f * (x[idx[:, 1]] - x[idx[:, 2]])
        cross = rng.random((n, d)) < cr
        cross[np.arange(n), rng.integers(0, d, n)] = True
        trial = np.clip(np.where(cross, mutant, x), lo, hi)
        ct = _eval(cost, trial)
        evals += n
        keep = ct <= c
        x[keep], c[keep] = trial[keep], ct[keep]
        now = float(np.min(c))
        since = 0 if now < best - rtol * abs(best) else since + 1
        best = min(best, now)
        if stall is not None and since >= stall:
            break
    i = int(np.argmin(c))
    return Result(x=x[i].copy(), cost=float(c[i]), iterations=gen, evaluations=evals)
