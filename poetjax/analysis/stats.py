"""Statistics of the study (paper §4): Mann-Whitney U, Bonferroni correction, star notation.

The paper compares methods pairwise with a Mann-Whitney U test and Bonferroni correction, and marks
p < 0.0001, 0.001, 0.01, 0.05 with ****, ***, ** and *. Here a *family* of tests is one figure panel
(one category: the 3 method pairs), so each p value is multiplied by the number of pairs compared
in that family (capped at 1). Tests are two-sided (scipy's ``mannwhitneyu``, its default method:
exact for small samples without ties, else the normal approximation); a directional finding
("A > B") holds when the corrected p is < 0.05 AND A ranks higher (U_A > n_A n_B / 2).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np
from scipy import stats as _sps

STAR_LEVELS = ((1e-4, "****"), (1e-3, "***"), (1e-2, "**"), (5e-2, "*"))
ALPHA = 0.05


def stars(p: float) -> str:
    """The paper's notation: '****' p < 0.0001, '***' < 0.001, '**' < 0.01, '*' < 0.05, else 'ns'
    (also for NaN)."""
    p = float(p)
    for level, mark in STAR_LEVELS:
        if p < level:
            return mark
    return "ns"


def bonferroni(pvalues, n_tests: int | None = None) -> np.ndarray:
    """Bonferroni-corrected p values: min(p * m, 1), m = ``n_tests`` or the number of p values."""
    p = np.asarray(pvalues, np.float64)
    m = p.size if n_tests is None else int(n_tests)
    return np.minimum(p * m, 1.0)


def smallest_p(n_a: int, n_b: int) -> float:
    """The smallest two-sided p this module's test gives samples of sizes n_a and n_b: that of two
    completely separated samples without ties (exact for small samples: 2 / C(n_a + n_b, n_a))."""
    return float(_sps.mannwhitneyu(np.arange(n_a), np.arange(n_a, n_a + n_b),
                                   alternative="two-sided").pvalue)


class Comparison(NamedTuple):
    """One pairwise test: groups a and b, sizes, U statistic of a, two-sided p, corrected p, stars
    (of the corrected p), medians and ``a_greater`` (a ranks higher: U > n_a n_b / 2)."""

    a: str
    b: str
    n_a: int
    n_b: int
    u: float
    p: float
    p_adj: float
    stars: str
    median_a: float
    median_b: float
    a_greater: bool

    def summary(self) -> str:
        return (f"{self.a} vs {self.b}: U={self.u:.1f}, p={self.p:.3g}, "
                f"p_bonf={self.p_adj:.3g} ({self.stars}); medians {self.median_a:.3g} vs "
                f"{self.median_b:.3g}; n={self.n_a},{self.n_b}")


def mann_whitney(a, b) -> tuple[float, float]:
    """(U of a, two-sided p) of scipy's Mann-Whitney U test; (nan, nan) when a group is empty or
    both are constant and equal (no information)."""
    a = np.asarray(a, np.float64).ravel()
    b = np.asarray(b, np.float64).ravel()
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size == 0 or b.size == 0:
        return float("nan"), float("nan")
    res = _sps.mannwhitneyu(a, b, alternative="two-sided")
    return float(res.statistic), float(res.pvalue)


def compare(groups: dict, pairs=None) -> list[Comparison]:
    """Pairwise Mann-Whitney U tests of ``groups`` {name: samples}, Bonferroni-corrected over the
    pairs tested (default: every pair, in insertion order)."""
    names = list(groups)
    pairs = list(itertools.combinations(names, 2)) if pairs is None else list(pairs)
    raw = []
    for a, b in pairs:
        xa = np.asarray(groups[a], np.float64).ravel()
        xb = np.asarray(groups[b], np.float64).ravel()
        xa, xb = xa[np.isfinite(xa)], xb[np.isfinite(xb)]
        u, p = mann_whitney(xa, xb)
        raw.append((a, b, xa, xb, u, p))
    p_adj = bonferroni([r[5] for r in raw]) if raw else []
    out = []
    for (a, b, xa, xb, u, p), pa in zip(raw, p_adj):
        med_a = float(np.median(xa)) if xa.size else float("nan")
        med_b = float(np.median(xb)) if xb.size else float("nan")
        greater = bool(np.isfinite(u) and u > xa.size * xb.size / 2.0)
        out.append(Comparison(a, b, int(xa.size), int(xb.size), u, p, float(pa), stars(pa),
                              med_a, med_b, greater))
    return out


def find(comparisons, a: str, b: str) -> tuple[Comparison, bool]:
    """The comparison of a and b in either order, and whether it was stored as (b, a)."""
    for c in comparisons:
        if (c.a, c.b) == (a, b):
            return c, False
        if (c.a, c.b) == (b, a):
            return c, True
    raise KeyError(f"no comparison of {a!r} and {b!r}")


def greater(comparisons, a: str, b: str, alpha: float = ALPHA) -> tuple[str, Comparison]:
    """Verdict of the claim "a > b": 'holds' (significant, a ranks higher), 'reversed' (significant,
    b ranks higher) or 'not significant'; and the comparison."""
    c, swapped = find(comparisons, a, b)
    if not np.isfinite(c.p_adj) or c.p_adj >= alpha:
        return "not significant", c
    a_high = c.a_greater if not swapped else c.u < c.n_a * c.n_b / 2.0
    return ("holds" if a_high else "reversed"), c
