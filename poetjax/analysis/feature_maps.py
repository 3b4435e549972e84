"""Feature maps (paper Fig. 5, docs/spec.md §7): morphologies projected on (total leg length, total
leg width), and the quality-diversity grid (best fitness per cell).

Total leg length = sum of the 4 segment heights, total width = sum of the 4 widths (pixels;
``poetjax.morphology.total_length`` / ``total_width``). The map's extent is the whole morphology
space: length in [4 x 8.5, 4 x 59.5] = [34, 238] px, width in [2 + 1.6 + 2 + 1.6, 14 + 11.2 + 14 +
11.2] = [7.2, 50.4] px, so maps of different runs share their axes and cells.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from poetjax import morphology

LENGTH_RANGE = (float(morphology.LOW[morphology.HEIGHT_IDX].sum()),
                float(morphology.HIGH[morphology.HEIGHT_IDX].sum()))
WIDTH_RANGE = (float(morphology.LOW[morphology.WIDTH_IDX].sum()),
               float(morphology.HIGH[morphology.WIDTH_IDX].sum()))
DEFAULT_BINS = 20


def features(legs) -> tuple[np.ndarray, np.ndarray]:
    """(total length (...), total width (...)) of legs (..., 8), pixels."""
    legs = np.asarray(legs, np.float64)
    return legs[..., morphology.HEIGHT_IDX].sum(-1), legs[..., morphology.WIDTH_IDX].sum(-1)


class QDGrid(NamedTuple):
    """best (bins_length, bins_width) best fitness per cell (NaN: no body seen there); count (same
    shape) bodies per cell; length_edges (bins_length + 1,), width_edges (bins_width + 1,)."""

    best: np.ndarray
    count: np.ndarray
    length_edges: np.ndarray
    width_edges: np.ndarray

    @property
    def coverage(self) -> float:
        """Fraction of cells holding at least one body."""
        return float((self.count > 0).mean())

    def filled(self, threshold: float) -> float:
        """Fraction of cells whose best fitness is >= ``threshold``."""
        with np.errstate(invalid="ignore"):
            return float(np.nan_to_num(self.best >= threshold).mean())


def qd_grid(legs, fitness, bins=DEFAULT_BINS, length_range=LENGTH_RANGE,
            width_range=WIDTH_RANGE) -> QDGrid:
    """The quality-diversity grid of bodies legs (N, 8) with fitness (N,).

    ``bins``: an int (both axes) or (bins_length, bins_width). Cells are equal-width over the ranges
    (the whole morphology space by default; values on the upper edge fall in the last cell, values
    outside are clipped in). Non-finite fitness (e.g. unevaluated initial bodies) counts towards
    ``count`` but not towards ``best``.
    """
    nl, nw = (bins, bins) if np.isscalar(bins) else bins
    nl, nw = int(nl), int(nw)
    if nl < 1 or nw < 1:
        raise ValueError(f"bins = {bins!r}: need at least one cell per axis")
    length, width = features(np.asarray(legs).reshape(-1, 8))
    fitness = np.asarray(fitness, np.float64).reshape(-1)
    le = np.linspace(*length_range, nl + 1)
    we = np.linspace(*width_range, nw + 1)
    il = np.clip(np.searchsorted(le, length, side="right") - 1, 0, nl - 1)
    iw = np.clip(np.searchsorted(we, width, side="right") - 1, 0, nw - 1)
    count = np.zeros((nl, nw), np.int64)
    np.add.at(count, (il, iw), 1)
    best = np.full((nl, nw), -np.inf)
    ok = np.isfinite(fitness)
    np.maximum.at(best, (il[ok], iw[ok]), fitness[ok])
    best[~np.isfinite(best)] = np.nan
    return QDGrid(best=best, count=count, length_edges=le, width_edges=we)
