"""poetjax.analysis.stats: Mann-Whitney U, Bonferroni, stars, verdicts (against scipy)."""

import numpy as np
import pytest
from scipy import stats as sps

from poetjax.analysis import stats


def test_mann_whitney_matches_scipy():
    rng = np.random.default_rng(0)
    cases = [(rng.normal(0, 1, 10), rng.normal(1, 1, 10)),          # exact method
             (rng.normal(0, 1, 100), rng.normal(0.3, 1, 80)),       # normal approximation
             (np.array([1.0, 2, 2, 3, 4]), np.array([2.0, 3, 3, 5]))]  # ties
    for a, b in cases:
        want = sps.mannwhitneyu(a, b, alternative="two-sided")
        u, p = stats.mann_whitney(a, b)
        assert u == pytest.approx(want.statistic) and p == pytest.approx(want.pvalue)
    # known values: complete separation of 5 vs 5 -> U = 0 / 25, exact p = 2 / C(10, 5)
    u, p = stats.mann_whitney([1, 2, 3, 4, 5], [6, 7, 8, 9, 10])
    assert u == 0.0 and p == pytest.approx(2 / 252)
    assert np.isnan(stats.mann_whitney([], [1.0])[1])
    u, p = stats.mann_whitney([1, 2, np.nan, -np.inf], [5, 6, np.inf])  # non-finite dropped
    assert u == pytest.approx(sps.mannwhitneyu([1, 2], [5, 6]).statistic)


def test_smallest_p_is_that_of_complete_separation_and_bounds_every_test():
    # exact for small samples: 2 / C(n_a + n_b, n_a); 3 runs against 3 can give no p below 0.1
    assert stats.smallest_p(3, 3) == pytest.approx(0.1)
    assert stats.smallest_p(2, 2) == pytest.approx(1 / 3)
    assert stats.smallest_p(5, 4) == pytest.approx(2 / 126)
    rng = np.random.default_rng(1)
    for n_a, n_b in [(3, 3), (3, 4), (10, 10)]:
        floor = stats.smallest_p(n_a, n_b)
        ps = [stats.mann_whitney(rng.normal(0, 1, n_a), rng.normal(3, 1, n_b))[1]
              for _ in range(50)]
        assert min(ps) >= floor - 1e-12 and min(ps) == pytest.approx(floor)


def test_bonferroni():
    np.testing.assert_allclose(stats.bonferroni([0.01, 0.02, 0.5]), [0.03, 0.06, 1.0])
    np.testing.assert_allclose(stats.bonferroni([0.01], n_tests=4), [0.04])


@pytest.mark.parametrize("p, s", [(0.0, "****"), (0.99e-4, "****"), (1e-4, "***"),
                                  (0.5e-3, "***"), (1e-3, "**"), (0.005, "**"), (0.01, "*"),
                                  (0.049, "*"), (0.05, "ns"), (0.5, "ns"), (1.0, "ns"),
                                  (float("nan"), "ns")])
def test_stars_thresholds(p, s):
    assert stats.stars(p) == s


def test_compare_and_verdicts():
    rng = np.random.default_rng(1)
    groups = {"static": rng.normal(0, 1, 30), "rri": rng.normal(0, 1, 30),
              "poet": rng.normal(3, 1, 30)}
    comps = stats.compare(groups)
    assert [(c.a, c.b) for c in comps] == [("static", "rri"), ("static", "poet"),
                                           ("rri", "poet")]
    for c in comps:
        want = sps.mannwhitneyu(groups[c.a], groups[c.b], alternative="two-sided")
        assert c.u == pytest.approx(want.statistic) and c.p == pytest.approx(want.pvalue)
        assert c.p_adj == pytest.approx(min(1.0, 3 * want.pvalue))
        assert c.stars == stats.stars(c.p_adj)
    assert stats.greater(comps, "poet", "static")[0] == "holds"
    assert stats.greater(comps, "static", "poet")[0] == "reversed"
    assert stats.greater(comps, "poet", "rri")[0] == "holds"
    assert stats.greater(comps, "rri", "poet")[0] == "reversed"
    assert stats.greater(comps, "static", "rri")[0] == "not significant"
    with pytest.raises(KeyError):
        stats.find(comps, "static", "nope")
    # two runs per method can never be significant after correction
    small = stats.compare({"a": [1.0, 2.0], "b": [5.0, 6.0]})
    assert small[0].p == pytest.approx(1 / 3) and small[0].stars == "ns"
