"""JSON output of numpy values: the one ``default=`` hook every softscope writer uses."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def default(obj: Any) -> Any:
    """``json.dumps(..., default=default)``: arrays as lists, numpy scalars as Python
    numbers (a non-finite one as null), paths and anything else as text."""
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        v = obj.item()
        return None if isinstance(v, float) and not np.isfinite(v) else v
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)
