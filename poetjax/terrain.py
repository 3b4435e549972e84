"""Environment parameters (the POET genome) and the terrain generator (docs/spec.md §3).

``EnvParams`` is a pytree of values plus presence flags; ``generate(key, params)`` turns it into a
fixed-size polyline ``Terrain`` (repeated x values make vertical walls) so that terrains with different
parameters go through one compiled function.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from poetjax.units import SCALE

TERRAIN_STEP = 14.0 / SCALE  # TS, metres
TERRAIN_LENGTH = 200  # grid points
TERRAIN_STARTPAD = 20  # flat grid points at the start
TERRAIN_HEIGHT = 400.0 / SCALE / 4.0  # H0, metres
FINISH_X = (TERRAIN_LENGTH - 10) * TERRAIN_STEP  # 88.67 m: the flag
START_X = TERRAIN_STEP * TERRAIN_STARTPAD / 2.0  # 4.667 m: hull start

# Novelty/feature vector layout and the mutation bounds of docs/spec.md §3 (lower, upper each).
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
    """Check one concrete (unbatched) EnvParams against the docs/spec.md §3 bounds (ValueError)."""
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
    stair hi, stair steps], absent features as 0 (docs/spec.md §5); batched params give (..., 8)."""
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

POINTS_PER_STEP = 4  # polyline points emitted per grid slot (padded by repeating a point)
NUM_POINTS = TERRAIN_LENGTH * POINTS_PER_STEP
MAX_OBSTACLES = 32  # >= 30: after the pad, each obstacle takes >= 1 slot plus >= 5 grass slots
PIT_DEPTH = 4.0 * TERRAIN_STEP
STAIR_WIDTH = 4  # grid slots (TS) per stair step
GRASS, PIT, STUMP, STAIR = 0, 1, 2, 3  # slot / obstacle kinds (0 = grass or "no obstacle")

# Grid x_i = i*TS in float32 (201 entries: x_200 bounds the last slot); the same values are used for
# every comparison so that walls and slot boundaries are exact float32 repeats.
_GRID_X = np.arange(TERRAIN_LENGTH + 1, dtype=np.float32) * np.float32(TERRAIN_STEP)
GRID_X = _GRID_X[:TERRAIN_LENGTH]
TERRAIN_END = float(GRID_X[-1])  # 199*TS: last grid point


@flax.struct.dataclass
class Terrain:
    """Ground polyline (solid below) plus obstacle metadata; a leading axis batches terrains.

    x, y: (NUM_POINTS,) float32 metres, x non-decreasing; equal consecutive x = vertical wall or a
    zero-length pad. Slot i owns points [4i, 4i+4), all with x in [x_i, x_{i+1}).
    slot_kind: (TERRAIN_LENGTH,) int32, GRASS/PIT/STUMP/STAIR of each grid slot.
    obs_*: (MAX_OBSTACLES,) per obstacle in order of appearance (unused entries: kind 0, zeros):
      kind (int32), x0 start x (first wall), x1 end x (pit far wall / stump far wall / end of the last
      tread; clipped to the terrain end), y0 ground height before, dy (pit: -4TS, stump: +height,
      stairs: signed total rise as drawn), complete (bool; False when truncated by the terrain end).
    """

    x: jax.Array
    y: jax.Array
    slot_kind: jax.Array
    obs_kind: jax.Array
    obs_x0: jax.Array
    obs_x1: jax.Array
    obs_y0: jax.Array
    obs_dy: jax.Array
    obs_complete: jax.Array

    @property
    def obs_mask(self) -> jax.Array:
        """(..., MAX_OBSTACLES) bool: entry holds an obstacle."""
        return self.obs_kind > 0


def _step(params: EnvParams, carry, inp):
    """One grid slot of the state machine; emits 4 points (xa,ya),(xa,yb),(xc,yb),(xc,yd)."""
    j, key, x, x_next = inp
    mode, rem, y, v, fresh, y0, b, hgt, sdir = carry
    ts = jnp.float32(TERRAIN_STEP)
    u = jax.random.uniform(key, (7,), jnp.float32)
    grass_len = 5 + jnp.minimum(jnp.floor(u[6] * 5.0).astype(jnp.int32), 4)  # randint(5, 10)

    # Grass stretch over: choose an enabled obstacle uniformly, or start another grass stretch.
    enabled = jnp.stack([params.has_pit, params.has_stump, params.has_stair])
    n_enabled = jnp.sum(enabled.astype(jnp.int32))
    need = (mode == GRASS) & (rem == 0)
    start = need & (n_enabled > 0)
    pick = jnp.minimum(jnp.floor(u[1] * n_enabled).astype(jnp.int32), jnp.maximum(n_enabled - 1, 0))
    chosen = jnp.argmax(enabled & (jnp.cumsum(enabled.astype(jnp.int32)) == pick + 1)) + 1
    mode = jnp.where(start, chosen.astype(jnp.int32), mode)
    rem = jnp.where(need & (n_enabled == 0), grass_len, rem)

    pit_lo, pit_hi = params.pit_gap[0], params.pit_gap[1]
    st_lo, st_hi = params.stump_height[0], params.stump_height[1]
    sr_lo, sr_hi = params.stair_height[0], params.stair_height[1]
    y0 = jnp.where(start, y, y0)
    b = jnp.where(start & (mode == PIT), x + (pit_lo + (pit_hi - pit_lo) * u[2]) * ts, b)
    hgt = jnp.where(start & (mode == STUMP), (st_lo + (st_hi - st_lo) * u[3]) * ts, hgt)
    # one riser height per staircase, drawn at its first slot (as the original's stairs)
    hgt = jnp.where(start & (mode == STAIR), (sr_lo + (sr_hi - sr_lo) * u[5]) * ts, hgt)
    sdir = jnp.where(start & (mode == STAIR), jnp.where(u[4] < 0.5, 1.0, -1.0), sdir)
    n_stair_slots = STAIR_WIDTH * params.stair_steps
    rem = jnp.where(start & (mode == STUMP), 2, rem)
    rem = jnp.where(start & (mode == STAIR), n_stair_slots, rem)

    # Grass (first slot after an obstacle keeps the height so the obstacle's last level continues).
    roughness = jnp.where(params.has_roughness, params.roughness, 0.0)
    v_new = 0.8 * v + 0.01 * jnp.sign(TERRAIN_HEIGHT - y)
    v_new = v_new + jnp.where(j >= TERRAIN_STARTPAD, (2.0 * u[0] - 1.0) / SCALE, 0.0)
    upd = (mode == GRASS) & ~fresh
    v = jnp.where(upd, v_new, v)
    y_grass = jnp.where(upd, y + roughness * v_new, y)

    # Pit: near wall at its first slot's x, far wall at b (closes in the slot containing b).
    bot = y0 - jnp.float32(PIT_DEPTH)
    last = j == TERRAIN_LENGTH - 1
    close = (b < x_next) & (~last | (b <= x))
    # Stump: slot 1 rises to the top at x_i, slot 2 drops back at x_{i+1}.
    top = y0 + hgt
    # Stairs: a riser of the staircase's height (hgt) at the start of every 4-slot step.
    riser = jnp.mod(n_stair_slots - rem, STAIR_WIDTH) == 0
    y_stair = y + jnp.where(riser, sdir * hgt, 0.0)

    is_pit, is_stump, is_stair = mode == PIT, mode == STUMP, mode == STAIR
    ya = jnp.select([is_pit, is_stump, is_stair],
                    [jnp.where(start, y0, bot), jnp.where(rem == 2, y0, top), y], y_grass)
    yb = jnp.select([is_pit, is_stump, is_stair], [bot, jnp.where(rem == 2, top, y0), y_stair],
                    y_grass)
    yd = jnp.where(is_pit, jnp.where(close, y0, bot), yb)
    xc = jnp.where(is_pit & close, b, x)

    y_out = jnp.select([is_pit, is_stump, is_stair], [y0, y0, y_stair], y_grass)
    rem = jnp.where(is_pit, rem, rem - 1)
    done = jnp.where(is_pit, close, (mode != GRASS) & (rem == 0))
    x1 = jnp.select([is_pit, is_stump], [b, x], x_next)
    dy = jnp.select([is_pit, is_stump], [-jnp.float32(PIT_DEPTH), hgt], y_stair - y0)
    meta = dict(start=start, kind=mode, x0=x, y0=y0, write=(mode != GRASS) & (done | last),
                x1=jnp.minimum(x1, jnp.float32(TERRAIN_END)),
                complete=done & (x1 <= jnp.float32(TERRAIN_END)), dy=dy)
    fresh = jnp.where(mode == GRASS, False, done)
    mode_next = jnp.where(done, GRASS, mode)
    rem = jnp.where(done, grass_len, rem)
    pts_x = jnp.stack([x, x, xc, xc])
    pts_y = jnp.stack([ya, yb, yb, yd])
    carry = (mode_next, rem, y_out, v, fresh, y0, b, hgt, sdir)
    return carry, (pts_x, pts_y, mode, meta)


def generate(key: jax.Array, params: EnvParams) -> Terrain:
    """Terrain for one (unbatched) EnvParams (docs/spec.md §3); pure, jittable, vmappable.

    Sizes are static, parameter values traced: one compilation serves every EnvParams.
    """
    f32 = jnp.float32
    h0 = f32(TERRAIN_HEIGHT)
    carry = (jnp.int32(GRASS), jnp.int32(TERRAIN_STARTPAD), h0, f32(0.0), jnp.bool_(False), h0,
             f32(0.0), f32(0.0), f32(1.0))
    inputs = (jnp.arange(TERRAIN_LENGTH, dtype=jnp.int32), jax.random.split(key, TERRAIN_LENGTH),
              jnp.asarray(_GRID_X[:-1]), jnp.asarray(_GRID_X[1:]))
    _, (px, py, slot_kind, m) = jax.lax.scan(lambda c, i: _step(params, c, i), carry, inputs)
    # Points of a slot meant to share a level are copies of one emitted value: XLA may compute a
    # level in two fusions that differ by an ulp (float contraction), which would leave a spurious
    # wall. Every slot's points 1-2 are yb; point 3 too except in a pit (far wall); grass: all 4.
    yb = py[:, 1]
    py = jnp.stack([jnp.where(slot_kind == GRASS, yb, py[:, 0]), yb, yb,
                    jnp.where(slot_kind == PIT, py[:, 3], yb)], axis=1)

    idx = jnp.cumsum(m["start"].astype(jnp.int32)) - 1
    drop = MAX_OBSTACLES  # out-of-range index: scatter drops it
    i_start = jnp.where(m["start"], idx, drop)
    i_end = jnp.where(m["write"], idx, drop)
    z = jnp.zeros(MAX_OBSTACLES, f32)
    return Terrain(
        x=px.reshape(-1), y=py.reshape(-1), slot_kind=slot_kind,
        obs_kind=jnp.zeros(MAX_OBSTACLES, jnp.int32).at[i_start].set(m["kind"], mode="drop"),
        obs_x0=z.at[i_start].set(m["x0"], mode="drop"),
        obs_y0=z.at[i_start].set(m["y0"], mode="drop"),
        obs_x1=z.at[i_end].set(m["x1"], mode="drop"),
        obs_dy=z.at[i_end].set(m["dy"], mode="drop"),
        obs_complete=jnp.zeros(MAX_OBSTACLES, bool).at[i_end].set(m["complete"], mode="drop"),
    )


def height_at(terrain: Terrain, x) -> jax.Array:
    """Surface height at x (any shape) for one unbatched Terrain; on a wall, its top.

    x is clamped to [0, last x]; between points the polyline is linearly interpolated.
    """
    xs, ys = terrain.x, terrain.y
    n = xs.shape[0]
    x = jnp.clip(jnp.asarray(x, jnp.float32), xs[0], xs[-1])
    hi = jnp.clip(jnp.searchsorted(xs, x, side="right"), 1, n - 1)
    lo = hi - 1
    dx = xs[hi] - xs[lo]
    frac = jnp.clip(jnp.where(dx > 0, (x - xs[lo]) / jnp.where(dx > 0, dx, 1.0), 0.0), 0.0, 1.0)
    interp = ys[lo] + frac * (ys[hi] - ys[lo])
    # Exact hits: runs of equal x lie within one slot (<= POINTS_PER_STEP points); take their top.
    win = jnp.clip(jnp.searchsorted(xs, x, side="left")[..., None] + jnp.arange(POINTS_PER_STEP),
                   0, n - 1)
    eq = xs[win] == x[..., None]
    top = jnp.max(jnp.where(eq, ys[win], -jnp.inf), axis=-1)
    return jnp.where(jnp.any(eq, axis=-1), top, interp)
