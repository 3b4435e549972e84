"""Environment parameters (the POET genome) and the terrain generator (REFERENCE §3).

``EnvParams`` is a pytree of values plus presence flags; ``generate(key, params)`` turns it into a
fixed-size polyline ``Terrain`` (repeated x values make vertical walls) so that terrains with different
parameters go through one compiled function.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

SCALE = 30.0
TERRAIN_STEP = 14.0 / SCALE  # TS, metres
TERRAIN_LENGTH = 200  # grid points
TERRAIN_STARTPAD = 20  # flat grid points at the start
TERRAIN_HEIGHT = 400.0 / SCALE / 4.0  # H0, metres
FINISH_X = (TERRAIN_LENGTH - 10) * TERRAIN_STEP  # 88.67 m: the flag
START_X = TERRAIN_STEP * TERRAIN_STARTPAD / 2.0  # 4.667 m: hull start

# Novelty/feature vector layout and the mutation bounds of REFERENCE §3 (lower, upper per entry).
FEATURE_NAMES = ("roughness", "pit_lo", "pit_hi", "stump_lo", "stump_hi", "stair_lo", "stair_hi",
                 "stair_steps")
ROUGHNESS_BOUNDS = (0.0, 10.0)
PIT_BOUNDS = ((0.1, 10.0), (0.8, 10.0))  # (lo bound range, hi bound range)
STUMP_BOUNDS = ((0.1, 5.0), (0.4, 5.0))
STAIR_BOUNDS = ((0.1, 5.0), (0.4, 5.0))
STAIR_STEPS_BOUNDS = (2, 9)
PIT_FIRST = (0.1, 0.8)
STUMP_FIRST = (0.1, 0.4)
STAIR_FIRST = (0.1, 0.4)
STAIR_STEPS_FIRST = 2


@flax.struct.dataclass
class EnvParams:
    """One environment's parameters; a leading axis batches environments.

    Shapes (unbatched): roughness (), pit_gap (2,), stump_height (2,), stair_height (2,) float32
    in terrain steps (TS); stair_steps () int32; has_* () bool presence flags. An absent feature
    contributes 0 to the feature vector and never appears in the terrain.
    """

    roughness: jax.Array
    pit_gap: jax.Array
    stump_height: jax.Array
    stair_height: jax.Array
    stair_steps: jax.Array
    has_roughness: jax.Array
    has_pit: jax.Array
    has_stump: jax.Array
    has_stair: jax.Array


def make(roughness=None, pit_gap=None, stump_height=None, stair_height=None, stair_steps=None,
         *, check: bool = True) -> EnvParams:
    """Build EnvParams from Python values; ``None`` means the feature is absent.

    ``stair_height`` and ``stair_steps`` come together (stairs need both). Raises ValueError naming
    the field, the value and the allowed range when ``check`` is set.
    """
    if (stair_height is None) != (stair_steps is None):
        raise ValueError("stair_height and stair_steps must be given together (stairs need both)")
    p = EnvParams(
        roughness=jnp.float32(0.0 if roughness is None else roughness),
        pit_gap=jnp.asarray((0.0, 0.0) if pit_gap is None else pit_gap, jnp.float32),
        stump_height=jnp.asarray((0.0, 0.0) if stump_height is None else stump_height, jnp.float32),
        stair_height=jnp.asarray((0.0, 0.0) if stair_height is None else stair_height, jnp.float32),
        stair_steps=jnp.int32(0 if stair_steps is None else stair_steps),
        has_roughness=jnp.bool_(roughness is not None),
        has_pit=jnp.bool_(pit_gap is not None),
        has_stump=jnp.bool_(stump_height is not None),
        has_stair=jnp.bool_(stair_height is not None),
    )
    if check:
        validate(p)
    return p


def flat() -> EnvParams:
    """The root environment: flat ground (roughness 0), no obstacles."""
    return make(roughness=0.0)


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if not (lo - 1e-5 <= value <= hi + 1e-5):
        raise ValueError(f"{name} = {value:.4g} is outside the allowed range [{lo}, {hi}]")


def validate(params: EnvParams) -> None:
    """Check one concrete (unbatched) EnvParams against REFERENCE §3 bounds; raise ValueError."""
    p = jax.tree.map(np.asarray, params)
    for name, leaf in zip(("roughness", "pit_gap", "stump_height", "stair_height"),
                          (p.roughness, p.pit_gap, p.stump_height, p.stair_height)):
        if not np.all(np.isfinite(leaf)):
            raise ValueError(f"{name}: non-finite value {leaf}")
    if p.has_roughness:
        _check_range("roughness", float(p.roughness), *ROUGHNESS_BOUNDS)
    for name, has, val, bounds in (("pit_gap", p.has_pit, p.pit_gap, PIT_BOUNDS),
                                   ("stump_height", p.has_stump, p.stump_height, STUMP_BOUNDS),
                                   ("stair_height", p.has_stair, p.stair_height, STAIR_BOUNDS)):
        if not has:
            continue
        lo, hi = float(val[0]), float(val[1])
        _check_range(f"{name}[0]", lo, *bounds[0])
        _check_range(f"{name}[1]", hi, *bounds[1])
        if lo > hi + 1e-6:
            raise ValueError(f"{name}: lower bound {lo:.4g} exceeds upper bound {hi:.4g}")
    if p.has_stair:
        _check_range("stair_steps", int(p.stair_steps), *STAIR_STEPS_BOUNDS)


def feature_vector(params: EnvParams) -> jax.Array:
    """Novelty features (8,) float32: [roughness, pit lo, pit hi, stump lo, stump hi, stair lo,
    stair hi, stair steps], absent features as 0 (REFERENCE §5). Works on batched params (..., 8)."""
    r = jnp.where(params.has_roughness, params.roughness, 0.0)
    pit = jnp.where(params.has_pit[..., None], params.pit_gap, 0.0)
    stump = jnp.where(params.has_stump[..., None], params.stump_height, 0.0)
    stair = jnp.where(params.has_stair[..., None], params.stair_height, 0.0)
    steps = jnp.where(params.has_stair, params.stair_steps, 0).astype(jnp.float32)
    return jnp.concatenate([r[..., None], pit, stump, stair, steps[..., None]], axis=-1)


def stack(params_list) -> EnvParams:
    """Stack a sequence of EnvParams along a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params_list)


def describe(params: EnvParams) -> dict:
    """A JSON-friendly dict of one concrete EnvParams (absent features as None)."""
    p = jax.tree.map(np.asarray, params)
    return {
        "roughness": float(p.roughness) if p.has_roughness else None,
        "pit_gap": [float(v) for v in p.pit_gap] if p.has_pit else None,
        "stump_height": [float(v) for v in p.stump_height] if p.has_stump else None,
        "stair_height": [float(v) for v in p.stair_height] if p.has_stair else None,
        "stair_steps": int(p.stair_steps) if p.has_stair else None,
    }


# ---------------------------------------------------------------------------------------------
# Terrain generation (generate) follows below.
