"""Novelty (mean distance to the k nearest archived environments) against brute force."""

import jax
import numpy as np

from poetjax import novelty

_nov = jax.jit(novelty.novelty, static_argnames=("k",))


def _brute(vec, archive, mask, k):
    d = np.sqrt(((archive[mask].astype(np.float64) - vec) ** 2).sum(-1))
    if d.size == 0:
        return 0.0
    return np.sort(d)[:k].mean()


def test_matches_brute_force_on_random_archives():
    rng = np.random.default_rng(0)
    c = 32  # one shape (one compilation); the mask varies how many rows are present
    for trial in range(40):
        archive = rng.uniform(0, 10, (c, 8)).astype(np.float32)
        mask = rng.random(c) < rng.uniform(0.1, 1.0)
        vec = rng.uniform(0, 10, 8).astype(np.float32)
        for k in (1, 5, 7):
            got = float(_nov(vec, archive, mask, k=k))
            np.testing.assert_allclose(got, _brute(vec, archive, mask, k), rtol=1e-5, atol=1e-5)


def test_fewer_than_k_and_empty():
    archive = np.zeros((6, 8), np.float32)
    archive[1, 0] = 3.0
    archive[2, 1] = 4.0
    mask = np.array([False, True, True, False, False, False])
    vec = np.zeros(8, np.float32)
    assert float(_nov(vec, archive, mask, k=5)) == 3.5  # mean of the two present
    assert float(_nov(vec, archive, np.zeros(6, bool), k=5)) == 0.0


def test_in_archive():
    archive = np.random.default_rng(1).uniform(0, 5, (5, 8)).astype(np.float32)
    mask = np.array([True, True, False, True, True])
    assert bool(novelty.in_archive(archive[1], archive, mask))
    assert bool(novelty.in_archive(archive[1] + 1e-6, archive, mask))
    assert not bool(novelty.in_archive(archive[2], archive, mask))  # masked row
    assert not bool(novelty.in_archive(archive[1] + np.float32(0.01), archive, mask))
