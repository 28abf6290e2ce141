"""JSON-safe values: numpy scalars and arrays to Python, non-finite floats to None.

JSON has no inf or nan; an infinite margin (no crossover) is reported as null everywhere: on the
CLI's ``--json``, in the history, on the dashboard's API.
"""

from __future__ import annotations

import math
from typing import Any


def plain(obj: Any) -> Any:
    """``obj`` with dict keys as str, numpy values as Python values and inf/nan as None."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if hasattr(obj, "tolist"):
        return plain(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
