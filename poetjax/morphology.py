"""The body genome: an (8,) leg-size array in the original's pixel units (SCALE = 30 px per metre).

Order: ``[L-up w, L-up h, L-low w, L-low h, R-up w, R-up h, R-low w, R-low h]`` (docs/spec.md §1).
Each entry lies within +-75% of its default (upper 8 x 34, lower 6.4 x 34).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from poetjax.units import SCALE  # noqa: F401 (pixels per metre; walker and render import it here)

NUM_LEG_PARAMS = 8
NAMES = ("l_up_w", "l_up_h", "l_low_w", "l_low_h", "r_up_w", "r_up_h", "r_low_w", "r_low_h")

DEFAULT_LEGS = np.array([8.0, 34.0, 6.4, 34.0, 8.0, 34.0, 6.4, 34.0], dtype=np.float32)
LOW = (0.25 * DEFAULT_LEGS).astype(np.float32)  # widths 8 -> 2, 6.4 -> 1.6; heights 34 -> 8.5
HIGH = (1.75 * DEFAULT_LEGS).astype(np.float32)  # widths 8 -> 14, 6.4 -> 11.2; heights 34 -> 59.5

WIDTH_IDX = np.array([0, 2, 4, 6])
HEIGHT_IDX = np.array([1, 3, 5, 7])


def default_legs() -> jax.Array:
    """The original walker's legs, shape (8,) float32 pixels."""
    return jnp.asarray(DEFAULT_LEGS)


def sample(key: jax.Array, n: int | None = None) -> jax.Array:
    """Uniform leg sizes within bounds: shape (8,) or (n, 8)."""
    shape = (NUM_LEG_PARAMS,) if n is None else (n, NUM_LEG_PARAMS)
    return jax.random.uniform(key, shape, jnp.float32, LOW, HIGH)


def clip(legs: jax.Array) -> jax.Array:
    """Clip leg sizes (..., 8) into their bounds."""
    return jnp.clip(legs, LOW, HIGH)


def validate(legs) -> np.ndarray:
    """Check a concrete leg-size array (..., 8); return it as float32 numpy or raise ValueError.

    The error names the offending entry, its value and the allowed range.
    """
    arr = np.asarray(legs, dtype=np.float64)
    if arr.shape[-1:] != (NUM_LEG_PARAMS,):
        raise ValueError(f"legs: expected shape (..., 8), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("legs: contains non-finite values")
    tol = 1e-4
    bad = (arr < LOW - tol) | (arr > HIGH + tol)
    if bad.any():
        idx = np.argwhere(bad)[0]
        j = int(idx[-1])
        raise ValueError(
            f"legs[{', '.join(map(str, idx))}] ({NAMES[j]}) = {arr[tuple(idx)]:.4g} is outside "
            f"the allowed range [{LOW[j]:.4g}, {HIGH[j]:.4g}] px"
        )
    return arr.astype(np.float32)


def total_length(legs: jax.Array) -> jax.Array:
    """Sum of the four segment heights (..., 8) -> (...), pixels (feature-map axis)."""
    return legs[..., HEIGHT_IDX].sum(-1)


def total_width(legs: jax.Array) -> jax.Array:
    """Sum of the four segment widths (..., 8) -> (...), pixels (feature-map axis)."""
    return legs[..., WIDTH_IDX].sum(-1)
