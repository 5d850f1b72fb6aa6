"""Comparing an env's constructor arguments with the ones a model of it assumes."""

from __future__ import annotations

from typing import Any

import numpy as np


def same_value(a: Any, b: Any) -> bool:
    """Equal values, numpy arrays and nested containers included (a tuple equals the list of its items, and an array
    of the same numbers): e.g. ``healthy_z_range=[0.7, inf]`` is the default ``(0.7, inf)``."""
    if a is b:
        return True
    try:
        if isinstance(a, dict) and isinstance(b, dict):
            return a.keys() == b.keys() and all(same_value(a[k], b[k]) for k in a)
        if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
            return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b, strict=True))
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            return bool(np.array_equal(a, b))
        return bool(a == b)
    except Exception:  # values that cannot be compared are different
        return False
