"""Morphological diversity (paper §4.1, docs/spec.md §7).

The diversity of an individual is its mean L1 distance (over the 8 leg sizes, pixels) to the P - 1
other individuals of its population; the diversity of a population is the mean over individuals.
Same definition as ``poetjax.ga.diversity`` (which the GA logs every generation), here in numpy for
saved populations, with a leading batch axis allowed.
"""

from __future__ import annotations

import numpy as np


def pairwise_l1(legs) -> np.ndarray:
    """L1 distances (..., P, P) between the individuals of legs (..., P, 8)."""
    legs = np.asarray(legs, np.float64)
    return np.abs(legs[..., :, None, :] - legs[..., None, :, :]).sum(-1)


def individual(legs) -> np.ndarray:
    """Diversity (..., P) of every individual of legs (..., P, 8): mean L1 distance to the others
    (0 when P < 2)."""
    legs = np.asarray(legs, np.float64)
    p = legs.shape[-2]
    if p < 2:
        return np.zeros(legs.shape[:-1])
    return pairwise_l1(legs).sum(-1) / (p - 1)


def population(legs) -> np.ndarray:
    """Population diversity (...) of legs (..., P, 8): the mean of ``individual``."""
    return individual(legs).mean(-1)
