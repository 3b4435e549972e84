"""Matched generations across runs: the study compares populations of the same age.

Every across-method measure of the report is taken over one generation window shared by every run,
generations ``0..G`` with ``G`` = the shortest run's last generation (``common_window``): the
diversity curves are cut at ``G``, "throughout the run" means the mean over generations ``1..G``,
late coverage the last quarter of ``0..G`` and "final" generation ``G``. With equal-length runs (the
presets: every method runs the preset's generations) ``G`` is every run's end; with unequal ones
the report refuses unless told to flag them (``ReportConfig.allow_unequal``), and the suites,
which score *final* populations, always refuse (``require_equal_length``).

The tracked population (Static, RRI: the only one; POET: the oldest active pair, the flat root's
until it is evicted past ``max_pairs``) is the record with the smallest environment id of each
generation (``history.History.tracked``); ``tracked_switch`` finds from which generation it is
another pair than the root's.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Window(NamedTuple):
    """The common generation window: generations ``0..end``; ``lengths`` {run path: its last
    generation}; ``equal``: every run ends at ``end``."""

    end: int
    lengths: dict
    equal: bool

    def describe(self) -> str:
        """One sentence for report.md naming the window."""
        if self.equal:
            return f"generations 0-{self.end} (every run ran {self.end} generations)"
        ends = sorted(set(self.lengths.values()))
        return (f"generations 0-{self.end}, the shortest run's (runs end at generations "
                f"{', '.join(map(str, ends))})")


def common_window(runs) -> Window:
    """The window shared by ``runs`` (``rundirs.Run``): up to the shortest run's last generation.
    ValueError if no run is given."""
    if not runs:
        raise ValueError("common_window: no runs")
    lengths = {str(r.path): int(r.generations) for r in runs}
    end = min(lengths.values())
    return Window(end=end, lengths=lengths, equal=len(set(lengths.values())) == 1)


def unequal_message(window: Window, what: str) -> str:
    """Why ``what`` refuses the runs of ``window`` (which differ in length)."""
    by_len: dict = {}
    for path, g in window.lengths.items():
        by_len.setdefault(g, []).append(path)
    parts = "; ".join(f"{g} generations: {', '.join(sorted(p))}" for g, p in sorted(by_len.items()))
    return (f"{what} needs runs of equal length (populations of the same age), but they differ "
            f"({parts}); run every method for the same --generations (resume the short ones with "
            f"a larger --generations)")


def require_equal_length(runs, what: str) -> Window:
    """The common window of ``runs``; ValueError naming every run's length unless all are equal."""
    w = common_window(runs)
    if not w.equal:
        raise ValueError(unequal_message(w, what))
    return w


def curve_in_window(curve, end: int):
    """A run's per-generation arrays (generation (G,), *values (G,)) cut to generations <= end."""
    g = np.asarray(curve[0])
    keep = g <= end
    return tuple(np.asarray(a)[keep] for a in curve)


def mean_in_window(generation, values, end: int, start: int = 1) -> float:
    """Mean of ``values`` over generations ``start..end`` (NaN entries ignored; NaN if none)."""
    g, v = np.asarray(generation), np.asarray(values, np.float64)
    sel = (g >= start) & (g <= end) & np.isfinite(v)
    return float(v[sel].mean()) if sel.any() else float("nan")


def late_start(end: int, late_fraction: float) -> int:
    """First generation of the late part (the last ``late_fraction``) of the window ``0..end``."""
    return max(1, int(np.ceil((1.0 - late_fraction) * end)))


def tracked_switch(history) -> dict | None:
    """When the tracked population stops being the root pair's (POET: the root evicted as the
    oldest pair past ``max_pairs``): ``{"generation": first generation tracked elsewhere,
    "env_id": the environment tracked then}``; None while the root (env_id 0) is tracked
    throughout (always for Static and RRI)."""
    h = history.tracked()
    other = np.flatnonzero(h.env_id != 0)
    if other.size == 0:
        return None
    i = int(other[0])
    return {"generation": int(h.generation[i]), "env_id": int(h.env_id[i])}
