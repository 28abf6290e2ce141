"""The report of a real tuned mcu5x history (five axes, plots included): wall time.

The history is built like the report tests' (tests/cloud/report/rephistory.py: captures on the
simulator, identified, tuned, applied, two axes re-captured); the report is then written
three times and the least time is compared with the target of a few seconds on 2 cores.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

TARGET_S = 10.0


def main() -> bool:
    from machdr.cloud.report import write_report
    from tests.cloud.report import rephistory   # `python -m bench` runs from the checkout's root
    with tempfile.TemporaryDirectory() as d:
        h = rephistory.build(Path(d) / "history")
        try:
            times = []
            for i in range(3):
                t0 = time.perf_counter()
                write_report(h["store"], h["data_dir"], "mcu5x", Path(d) / f"out{i}")
                times.append(time.perf_counter() - t0)
        finally:
            h["store"].close()
    best = min(times)
    print(f"report of five axes: best {best:.2f} s of {len(times)} "
          f"(runs {', '.join(f'{t:.2f}' for t in times)}; target < {TARGET_S:g} s)")
    return best < TARGET_S


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
