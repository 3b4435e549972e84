"""Durations as people read them in progress lines: ``3h05m``, ``4m07s``, ``12s``."""

from __future__ import annotations

import math


def fmt_duration(s: float) -> str:
    """``s`` seconds rounded to the second and written with its two largest units; ``?`` when
    not finite (an ETA before any timing)."""
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")
