"""Run every benchmark module (``python -m bench [name ...]``); each prints its own numbers."""

from __future__ import annotations

import importlib
import pkgutil
import sys
import time

import bench


def main(argv: list[str]) -> int:
    names = sorted(m.name for m in pkgutil.iter_modules(bench.__path__) if m.name.startswith("bench_"))
    chosen = [n for n in names if not argv or any(a in n for a in argv)]
    failed = 0
    for name in chosen:
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        mod = importlib.import_module(f"bench.{name}")
        ok = mod.main()
        print(f"== {name}: {'ok' if ok in (None, True) else 'TARGET MISSED'} "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)
        failed += ok is False
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
