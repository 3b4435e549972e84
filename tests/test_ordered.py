"""poetjax.ordered: fixed-order sums equal numpy's up to round-off and give the same bits alone,
vmapped and jitted (what batched-seed bit-identity rests on)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax.ordered import ordered_mean, ordered_sum


@pytest.mark.parametrize("axis", [0, 1, -1, None])
def test_values_match_numpy(axis):
    x = np.random.RandomState(0).randn(5, 7, 3).astype(np.float32)
    np.testing.assert_allclose(ordered_sum(x, axis), x.astype(np.float64).sum(axis=axis),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ordered_mean(x, axis), x.astype(np.float64).mean(axis=axis),
                               rtol=1e-5, atol=1e-5)
    assert ordered_sum(np.zeros((3, 0), np.float32), -1).shape == (3,)


def test_same_bits_alone_vmapped_and_jitted():
    x = jax.random.normal(jax.random.PRNGKey(1), (6, 192, 8)) * 100.0
    alone = np.stack([np.asarray(ordered_sum(x[i], None)) for i in range(6)])
    batched = np.asarray(jax.jit(jax.vmap(lambda v: ordered_sum(v, None)))(x))
    nested = np.asarray(jax.jit(jax.vmap(jax.vmap(lambda v: ordered_sum(v, -1))))(x))
    np.testing.assert_array_equal(alone, batched)
    for i in range(6):
        np.testing.assert_array_equal(np.asarray(ordered_sum(x[i], -1)), nested[i])
    assert float(jnp.abs(jnp.asarray(alone) - x.sum((1, 2))).max()) < 1e-1
