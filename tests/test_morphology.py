"""Leg-size genome (docs/spec.md §1): bounds, sampling, validation."""

import jax
import numpy as np
import pytest

from poetjax import morphology as M


def test_bounds_values():
    np.testing.assert_allclose(M.LOW[M.WIDTH_IDX], [2.0, 1.6, 2.0, 1.6], rtol=1e-6)
    np.testing.assert_allclose(M.HIGH[M.WIDTH_IDX], [14.0, 11.2, 14.0, 11.2], rtol=1e-6)
    np.testing.assert_allclose(M.LOW[M.HEIGHT_IDX], 8.5, rtol=1e-6)
    np.testing.assert_allclose(M.HIGH[M.HEIGHT_IDX], 59.5, rtol=1e-6)
    np.testing.assert_array_equal(M.default_legs(), np.float32([8, 34, 6.4, 34, 8, 34, 6.4, 34]))
    assert len(M.NAMES) == M.NUM_LEG_PARAMS == 8
    assert M.LOW.dtype == M.HIGH.dtype == np.float32


def test_sample_within_bounds_and_roughly_uniform():
    assert M.sample(jax.random.key(1)).shape == (8,)
    s = np.asarray(M.sample(jax.random.key(0), 4000))
    assert s.shape == (4000, 8) and s.dtype == np.float32
    assert np.all(s >= M.LOW) and np.all(s <= M.HIGH)
    u = (s - M.LOW) / (M.HIGH - M.LOW)  # should be U(0, 1) per column
    np.testing.assert_allclose(u.mean(0), 0.5, atol=0.03)
    np.testing.assert_allclose(u.var(0), 1 / 12, atol=0.01)
    for col in u.T:
        hist = np.histogram(col, bins=10, range=(0, 1))[0]
        assert hist.min() > 320 and hist.max() < 480  # expected 400 per bin
    assert np.abs(np.corrcoef(u.T) - np.eye(8)).max() < 0.08  # entries independent
    assert not np.array_equal(s, np.asarray(M.sample(jax.random.key(1), 4000)))
    np.testing.assert_array_equal(s, np.asarray(M.sample(jax.random.key(0), 4000)))


def test_clip_and_totals():
    legs = np.array([[0.0, 100.0, 5.0, 34.0, 20.0, 1.0, 1.0, 60.0]], np.float32)
    c = np.asarray(M.clip(legs))
    np.testing.assert_allclose(c, [[2.0, 59.5, 5.0, 34.0, 14.0, 8.5, 1.6, 59.5]], rtol=1e-6)
    d = M.default_legs()
    assert float(M.total_length(d)) == pytest.approx(136.0)
    assert float(M.total_width(d)) == pytest.approx(28.8)
    assert M.total_length(np.stack([d, d])).shape == (2,)


def test_validate_accepts_bounds_and_returns_float32():
    for legs in (M.DEFAULT_LEGS, M.LOW, M.HIGH, np.stack([M.LOW, M.HIGH])):
        out = M.validate(legs)
        assert out.dtype == np.float32
        np.testing.assert_array_equal(out, legs)


@pytest.mark.parametrize("index, value, field, lo, hi", [
    (0, 1.0, "l_up_w", "2", "14"),
    (1, 60.0, "l_up_h", "8.5", "59.5"),
    (2, 11.5, "l_low_w", "1.6", "11.2"),
    (7, 8.0, "r_low_h", "8.5", "59.5"),
])
def test_validate_names_field_and_range(index, value, field, lo, hi):
    legs = M.DEFAULT_LEGS.copy()
    legs[index] = value
    with pytest.raises(ValueError) as err:
        M.validate(legs)
    msg = str(err.value)
    assert f"legs[{index}]" in msg and field in msg and f"[{lo}, {hi}]" in msg


def test_validate_batched_index_shape_and_nonfinite():
    legs = np.stack([M.DEFAULT_LEGS, M.DEFAULT_LEGS])
    legs[1, 3] = 70.0
    with pytest.raises(ValueError, match=r"legs\[1, 3\] \(l_low_h\)"):
        M.validate(legs)
    with pytest.raises(ValueError, match="shape"):
        M.validate(np.zeros(7))
    bad = M.DEFAULT_LEGS.copy()
    bad[0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        M.validate(bad)
