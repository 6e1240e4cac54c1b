"""Plain JSON values: the one way fusionlab turns numbers, arrays and enums into JSON.

Every ``to_dict`` that goes into a file (``results.json``, a calibration, a checkpoint's
record) passes through :func:`json_clean`: mappings with string keys, lists, ``bool``, ``int``,
``float`` (NaN and infinities as ``None``, which ``json.dumps(..., allow_nan=False)`` accepts),
enums as their values, numpy scalars and arrays as Python ones.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from enum import Enum
from typing import Any

import numpy as np

__all__ = ["json_float", "json_clean"]


def json_float(x: float | None) -> float | None:
    """A JSON-safe float: NaN and infinities become None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def json_clean(x: Any) -> Any:
    """Plain JSON types, recursively, with NaN and infinities as None."""
    if isinstance(x, Mapping):
        return {str(k): json_clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_clean(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return json_float(float(x))
    if isinstance(x, Enum):
        return x.value
    return x
