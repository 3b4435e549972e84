"""JSON-friendly values: the one definition of finite-or-None and of numpy -> JSON conversion
(metrics.jsonl, results.json and the run library's files are strict JSON: no NaN / inf)."""

from __future__ import annotations

import math

import numpy as np


def finite_or_none(x) -> float | None:
    """``float(x)``, or None where it is NaN / inf."""
    x = float(x)
    return x if math.isfinite(x) else None


def jsonable(x):
    """``x`` with numpy arrays / scalars turned into lists / Python numbers (non-finite floats into
    None) and dict keys into strings, recursively."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return finite_or_none(x)
    if isinstance(x, np.integer):
        return int(x)
    return x
