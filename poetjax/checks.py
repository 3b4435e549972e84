"""Type predicates shared by the config validators (each names its field in its own error)."""

from __future__ import annotations

import math

import numpy as np


def is_int(x) -> bool:
    """A Python or numpy integer, not a bool."""
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def is_real(x) -> bool:
    """A finite Python or numpy real number, not a bool."""
    return (isinstance(x, (int, float, np.integer, np.floating))
            and not isinstance(x, (bool, np.bool_)) and math.isfinite(float(x)))


def field_error(cfg, name: str | None = None):
    """A ``bad(field, allowed)`` that raises ValueError naming ``name.field`` (default: the config's
    class), its value and the allowed range; shared by every config validator."""
    name = type(cfg).__name__ if name is None else name

    def bad(field: str, allowed: str):
        raise ValueError(f"{name}.{field} = {getattr(cfg, field)!r} is invalid: must be {allowed}")

    return bad
