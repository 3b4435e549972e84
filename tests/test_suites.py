"""Generalisation suites (docs/spec.md §7): exact category ranges, fixed key, local mutations."""

import jax
import numpy as np

from poetjax import terrain
from poetjax.analysis import suites


def _env(envs, i):
    return jax.tree.map(lambda x: x[i], envs)


def test_global_suite_categories_exact():
    suite = suites.generalisation_suite()
    assert tuple(suite) == suites.CATEGORIES == ("flat", "simple", "one", "two", "three")
    th = np.asarray(suites.THRESHOLDS)
    np.testing.assert_allclose(th, [3.0, 2.5, 1.5])
    for name, envs in suite.items():
        assert envs.roughness.shape == (10,), name
        for i in range(10):
            terrain.validate(_env(envs, i))  # inside the docs/spec.md §3 bounds
        vals = suites.difficulty_values(envs)
        above = suites.above_threshold(envs)
        if name == "flat":
            np.testing.assert_array_equal(np.asarray(terrain.feature_vector(envs)), 0.0)
            assert not envs.has_pit.any() and not envs.has_stump.any()
            continue
        # stumps, pits and roughness all present; no stairs
        assert envs.has_roughness.all() and envs.has_pit.all() and envs.has_stump.all()
        assert not envs.has_stair.any()
        assert (envs.pit_gap[:, 0] <= envs.pit_gap[:, 1]).all()
        assert (envs.stump_height[:, 0] <= envs.stump_height[:, 1]).all()
        n = suites.N_ABOVE[name]
        np.testing.assert_array_equal(above.sum(1), n)  # exactly n features above
        assert (vals[~above] < th[np.nonzero(~above)[1]]).all()
        assert (vals[above] >= th[np.nonzero(above)[1]]).all()
        assert (vals[above] < 2.0 * th[np.nonzero(above)[1]]).all()
        if name == "simple":
            assert (vals < th).all()  # every simple environment below all three thresholds
            assert (vals > 0).all()  # and every feature present with a positive value
    # the one / two / three categories mix which features are above
    assert len({tuple(r) for r in suites.above_threshold(suite["one"])}) > 1
    assert len({tuple(r) for r in suites.above_threshold(suite["two"])}) > 1


def test_global_suite_fixed_key():
    a = suites.generalisation_suite()
    b = suites.generalisation_suite()
    for c in suites.CATEGORIES:
        for x, y in zip(jax.tree.leaves(a[c]), jax.tree.leaves(b[c])):
            np.testing.assert_array_equal(x, y)
    other = suites.generalisation_suite(suites.SuiteConfig(seed=1))
    assert not np.array_equal(other["simple"].roughness, a["simple"].roughness)
    small = suites.generalisation_suite(suites.SuiteConfig(per_category=3))
    assert small["two"].roughness.shape == (3,)


def test_params_from_features_roundtrip():
    envs = terrain.stack([terrain.flat(), terrain.make(pit_gap=(0.5, 1.5)),
                          terrain.make(roughness=2.0, stump_height=(0.2, 0.9),
                                       stair_height=(0.3, 0.6), stair_steps=4)])
    f = np.asarray(terrain.feature_vector(envs))
    back = suites.params_from_features(f)
    np.testing.assert_array_equal(np.asarray(terrain.feature_vector(back)), f)
    np.testing.assert_array_equal(back.has_pit, [False, True, False])
    np.testing.assert_array_equal(back.has_stair, [False, False, True])


def test_local_suite_offsets():
    envs = terrain.stack([terrain.flat()])
    suite = suites.local_suite(envs, counts=(0, 1, 2, 4, 8), per_class=10)
    assert sorted(suite) == [0, 1, 2, 4, 8]
    f0 = np.asarray(terrain.feature_vector(envs))[0]
    offsets = np.array([2.4, 0.8, 0.8, 0.8])
    for k, (mutated, sources) in suite.items():
        np.testing.assert_array_equal(sources, 0)
        f = np.asarray(terrain.feature_vector(mutated))
        for i in range(10):
            terrain.validate(_env(mutated, i))
        # each mutation adds its offset to one of roughness, pit hi, stump hi, stair hi
        steps = (f[:, [0, 2, 4, 6]] - f0[[0, 2, 4, 6]]) / offsets
        if k == 0:
            np.testing.assert_array_equal(f, f0[None].repeat(10, 0))
        elif k <= 4:  # no clipping possible from flat in <= 4 mutations
            np.testing.assert_allclose(steps.sum(1), k, atol=1e-5)
            np.testing.assert_allclose(steps, np.round(steps), atol=1e-5)
            # ranges move both bounds together; new stairs get 2 steps
            np.testing.assert_allclose(f[:, 1][f[:, 2] > 0], f[:, 2][f[:, 2] > 0])
            assert (f[:, 7][f[:, 6] > 0] == 2).all()
        else:
            assert (steps.sum(1) <= k + 1e-5).all()
    # more mutations are harder on average
    mean = [np.asarray(terrain.feature_vector(suite[k][0])).sum() for k in (0, 1, 2, 4, 8)]
    assert all(a < b for a, b in zip(mean, mean[1:]))


def test_local_suite_sources_cycle():
    envs = terrain.stack([terrain.make(roughness=float(r)) for r in (0.0, 1.0, 2.0)])
    suite = suites.local_suite(envs, counts=(0, 1), per_class=7)
    mutated, sources = suite[0]
    assert sorted(np.bincount(sources, minlength=3)) == [2, 2, 3]
    np.testing.assert_allclose(mutated.roughness, np.array([0.0, 1.0, 2.0])[sources])
    np.testing.assert_array_equal(suite[1][1], sources)  # the same sources in every class
    again = suites.local_suite(envs, counts=(0, 1), per_class=7)
    np.testing.assert_array_equal(again[1][0].roughness, suite[1][0].roughness)
