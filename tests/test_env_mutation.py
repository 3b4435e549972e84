"""Environment mutation (docs/spec.md §3 table) and RRI hardening."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import env_mutation as em
from poetjax import terrain

N = 3000
TOL = 1e-5


def _parents():
    return {
        "flat": terrain.flat(),
        "mid": terrain.make(roughness=4.0, pit_gap=(3.0, 6.0), stump_height=(1.0, 3.0),
                            stair_height=(1.0, 3.0), stair_steps=5),
        "low": terrain.make(roughness=0.0, pit_gap=(0.1, 0.8), stump_height=(0.1, 0.4),
                            stair_height=(0.1, 0.4), stair_steps=2),
        "high": terrain.make(roughness=10.0, pit_gap=(10.0, 10.0), stump_height=(5.0, 5.0),
                             stair_height=(5.0, 5.0), stair_steps=9),
        "no_roughness": terrain.make(stump_height=(0.1, 0.4)),
    }


_batched = jax.jit(jax.vmap(em.mutate, in_axes=(0, None)))


def _children(parent, seed=0, n=N):
    return jax.tree.map(np.asarray, _batched(jax.random.split(jax.random.PRNGKey(seed), n), parent))


@pytest.fixture(scope="module")
def kids():
    return {name: (jax.tree.map(np.asarray, p), _children(p, seed=i))
            for i, (name, p) in enumerate(_parents().items())}


def test_deterministic_per_key_and_jit_vmap_consistent():
    p = _parents()["mid"]
    k = jax.random.PRNGKey(42)
    a, b = em.mutate(k, p), jax.jit(em.mutate)(k, p)
    batch = _batched(jnp.stack([k, jax.random.PRNGKey(7)]), p)
    for x, y, z in zip(jax.tree.leaves(a), jax.tree.leaves(b), jax.tree.leaves(batch)):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z[0])
    other = em.mutate(jax.random.PRNGKey(43), p)
    assert any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(other)))


def test_always_changes_something(kids):
    for name, (parent, c) in kids.items():
        pf = np.asarray(terrain.feature_vector(parent))
        cf = np.asarray(terrain.feature_vector(c))
        assert np.all(np.any(cf != pf, axis=1)), name


def test_bounds_and_order(kids):
    for name, (_, c) in kids.items():
        assert np.all(c.roughness[c.has_roughness] >= 0.0) and np.all(c.roughness <= 10.0 + TOL)
        for field, bounds in (("pit_gap", terrain.PIT_BOUNDS), ("stump_height", terrain.STUMP_BOUNDS),
                              ("stair_height", terrain.STAIR_BOUNDS)):
            has = getattr(c, "has_" + {"pit_gap": "pit", "stump_height": "stump",
                                        "stair_height": "stair"}[field])
            v = getattr(c, field)[has]
            assert np.all(v[:, 0] >= bounds[0][0] - TOL) and np.all(v[:, 0] <= bounds[0][1] + TOL)
            assert np.all(v[:, 1] >= bounds[1][0] - TOL) and np.all(v[:, 1] <= bounds[1][1] + TOL)
            assert np.all(v[:, 0] <= v[:, 1]), (name, field)
        steps = c.stair_steps[c.has_stair]
        assert np.all((steps >= 2) & (steps <= 9))
        for i in range(0, N, 97):  # the library's own validator agrees
            terrain.validate(jax.tree.map(lambda x: x[i], c))


def _range_candidates(old, step, bounds):
    """Every value the sorted pair can take after one step of each bound (signs +-)."""
    out = []
    for s0 in (-1, 1):
        for s1 in (-1, 1):
            lo = np.clip(old[0] + s0 * step, *bounds[0])
            hi = np.clip(old[1] + s1 * step, *bounds[1])
            out.append(sorted((lo, hi)))
    return np.array(out)


def test_mutation_steps_match_table(kids):
    for name in ("mid", "low", "high"):
        parent, c = kids[name]
        dr = np.abs(c.roughness - parent.roughness)
        assert np.all(dr <= em.ROUGHNESS_STEP + TOL)
        for field, step, bounds in (("pit_gap", 0.4, terrain.PIT_BOUNDS),
                                    ("stump_height", 0.2, terrain.STUMP_BOUNDS),
                                    ("stair_height", 0.2, terrain.STAIR_BOUNDS)):
            old = getattr(parent, field)
            cands = np.vstack([_range_candidates(old, step, bounds), [old]])  # or unchanged
            new = getattr(c, field)
            d = np.abs(new[:, None, :] - cands[None, :, :]).max(-1).min(-1)
            assert np.all(d <= TOL), (name, field)
        ds = c.stair_steps - parent.stair_steps
        assert set(np.unique(ds)) <= {-1, 0, 1}


def test_mutation_probability_and_signs(kids):
    parent, c = kids["mid"]
    # P(feature selected | at least one selected) = 0.2 / (1 - 0.8**5); at mid range every
    # selected feature changes (roughness with probability 1).
    expected = 0.2 / (1 - 0.8 ** 5)
    changed = {
        "roughness": c.roughness != parent.roughness,
        "pit": np.any(c.pit_gap != parent.pit_gap, 1),
        "stump": np.any(c.stump_height != parent.stump_height, 1),
        "stair_h": np.any(c.stair_height != parent.stair_height, 1),
        "steps": c.stair_steps != parent.stair_steps,
    }
    for name, ch in changed.items():
        assert abs(ch.mean() - expected) < 0.035, (name, ch.mean())
    moved = changed["pit"]
    up = (c.pit_gap[moved, 0] > parent.pit_gap[0])
    assert abs(up.mean() - 0.5) < 0.06
    # both bounds always move by exactly 0.4 when selected in mid range
    np.testing.assert_allclose(np.abs(c.pit_gap[moved] - parent.pit_gap), 0.4, atol=TOL)


def test_absent_features_appear_at_first_value(kids):
    _, c = kids["flat"]
    assert np.all(c.has_roughness)
    np.testing.assert_allclose(c.pit_gap[c.has_pit], np.broadcast_to(terrain.PIT_FIRST,
                                                                      (c.has_pit.sum(), 2)))
    np.testing.assert_allclose(c.stump_height[c.has_stump], np.broadcast_to(
        terrain.STUMP_FIRST, (c.has_stump.sum(), 2)))
    np.testing.assert_allclose(c.stair_height[c.has_stair], np.broadcast_to(
        terrain.STAIR_FIRST, (c.has_stair.sum(), 2)))
    assert np.all(c.stair_steps[c.has_stair] == terrain.STAIR_STEPS_FIRST)
    assert c.has_pit.any() and c.has_stump.any() and c.has_stair.any()
    # roughness absent counts as 0: when it becomes present it is one step from 0
    _, c2 = kids["no_roughness"]
    r = c2.roughness[c2.has_roughness]
    assert r.size and np.all((r >= 0) & (r <= 0.6 + TOL))


def test_harden_each_feature():
    p = _parents()["mid"]
    k = jax.random.PRNGKey(3)
    h = jax.jit(em.harden)  # feature traced
    r = h(k, p, em.ROUGHNESS)
    assert 4.0 <= float(r.roughness) <= 4.6 + TOL
    np.testing.assert_allclose(h(k, p, em.PIT).pit_gap, [3.4, 6.4], atol=TOL)
    np.testing.assert_allclose(h(k, p, em.STUMP).stump_height, [1.2, 3.2], atol=TOL)
    np.testing.assert_allclose(h(k, p, em.STAIR_HEIGHT).stair_height, [1.2, 3.2], atol=TOL)
    assert int(h(k, p, em.STAIR_STEPS).stair_steps) == 6
    # only the chosen feature moves
    out = h(k, p, em.PIT)
    for f in ("roughness", "stump_height", "stair_height", "stair_steps"):
        np.testing.assert_array_equal(getattr(out, f), getattr(p, f))
    # at the top of its range a feature stays put; absent features appear
    top = _parents()["high"]
    np.testing.assert_allclose(h(k, top, em.PIT).pit_gap, [10.0, 10.0])
    assert int(h(k, top, em.STAIR_STEPS).stair_steps) == 9
    flat = terrain.flat()
    np.testing.assert_allclose(h(k, flat, em.PIT).pit_gap, terrain.PIT_FIRST)
    s = h(k, flat, em.STAIR_STEPS)
    assert bool(s.has_stair) and int(s.stair_steps) == 2
