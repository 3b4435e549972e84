"""Predicates and limits shared by the config validators (each names its field in its own error),
and ``is_traced`` (inside a jax transformation?), which host-side checks and dispatch share."""

from __future__ import annotations

import math

import jax
import numpy as np

BUDGET_MAX = 2_000_000_000  # evaluation counters are int32; keep room for one generation's overshoot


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


def each(cfg, bad, fields, ok, allowed: str) -> None:
    """``bad(field, allowed)`` for the first of ``fields`` of ``cfg`` whose value fails ``ok``."""
    for field in fields:
        if not ok(getattr(cfg, field)):
            bad(field, allowed)


def int_at_least(lo: int):
    """``ok`` for ``each``: an int (``is_int``) >= lo."""
    return lambda v: is_int(v) and v >= lo


def real_in(lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False):
    """``ok`` for ``each``: a finite real in [lo, hi] (or (lo, hi] when ``lo_open``)."""
    return lambda v: is_real(v) and (lo < float(v) if lo_open else lo <= float(v)) and float(v) <= hi


def check_budget(bad, budget) -> None:
    """The ``budget`` field of every method config: None (no cap) or an int in [1, BUDGET_MAX]
    (``bad`` from ``field_error``)."""
    if budget is not None and (not is_int(budget) or not 1 <= budget <= BUDGET_MAX):
        bad("budget", f"None (no cap) or an int in [1, {BUDGET_MAX}]")


def is_traced(tree) -> bool:
    """Whether any leaf of ``tree`` is a jax tracer (the value is abstract, inside jit / vmap /
    eval_shape), so host-side checks and Python dispatch on it must be skipped."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree))
