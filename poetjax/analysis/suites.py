"""Generalisation suites (paper §4.3, docs/spec.md §7): unseen environments, rising difficulty.

Global suite: 5 categories x ``per_category`` (10) environments, drawn from a FIXED key
(``SUITE_SEED``), so every method and every run is tested on exactly the same environments:

* ``flat``: flat ground (roughness 0, nothing else);
* ``simple``: stumps, pits and roughness all present, all BELOW their thresholds;
* ``one`` / ``two`` / ``three``: the same three features present, exactly 1 / 2 / 3 of them (chosen
  uniformly per environment) AT OR ABOVE their threshold, the others below.

Thresholds (the paper's, after Wang et al. 2019): roughness 3.0, pit gap 2.5, stump height 1.5 TS.
Decision: a range feature's difficulty value is its UPPER bound (``pit_gap[1]``,
``stump_height[1]``, as Wang et al.'s "stump_high", "gap_high"), so "below" means ``hi <
threshold``. Values are drawn uniformly: below, roughness in [0, 3), pit hi in [0.8, 2.5), stump hi
in [0.4, 1.5); above, in [threshold, ``above_factor`` x threshold) (default x2: roughness [3, 6),
pit hi [2.5, 5), stump hi [1.5, 3); the paper gives no upper limit, and the feature bounds (10, 10,
5) would make most environments impossible); a range's lower bound is uniform in [its minimum, hi].
No stairs (the paper's categories name only stumps, pits and roughness).

Local suites: a run's OWN environments (Static: flat; RRI: its five; POET: its active pairs', each
scored with the population trained there), mutated 0 (the originals), 1, 2, 4 and 8 times, where a
mutation picks one feature uniformly among roughness, pit gap, stump height and stair height and
adds the paper's offset: +2.4 to roughness, +0.8 to both bounds of a range (an absent feature counts
as 0 and becomes present; new stairs get 2 steps), clipped to the feature bounds.
``per_class`` (10) environments per class; environment i of a class mutates source
``sources[i]`` (a fixed-key permutation of the run's environments, cycled), so with fewer sources
than ``per_class`` every source is used about equally.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from poetjax import terrain
from poetjax.terrain import EnvParams

CATEGORIES = ("flat", "simple", "one", "two", "three")
N_ABOVE = {"flat": None, "simple": 0, "one": 1, "two": 2, "three": 3}
THRESHOLD_NAMES = ("roughness", "pit_gap", "stump_height")
THRESHOLDS = (3.0, 2.5, 1.5)  # roughness, pit gap (hi), stump height (hi), in TS
SUITE_SEED = 2021
LOCAL_COUNTS = (0, 1, 2, 4, 8)
LOCAL_FEATURES = ("roughness", "pit_gap", "stump_height", "stair_height")
LOCAL_OFFSETS = (2.4, 0.8, 0.8, 0.8)
LOCAL_SEED = 7
_EPS = 1e-3  # "below" draws stay this far under the threshold (float32 rounding)


@dataclasses.dataclass(frozen=True)
class SuiteConfig:
    """per_category environments per category; seed of the fixed key; above_factor: "above" values
    are drawn in [threshold, above_factor x threshold)."""

    per_category: int = 10
    seed: int = SUITE_SEED
    above_factor: float = 2.0

    def __post_init__(self):
        if self.per_category < 1:
            raise ValueError(f"SuiteConfig.per_category = {self.per_category}: must be >= 1")
        if not self.above_factor > 1.0:
            raise ValueError(f"SuiteConfig.above_factor = {self.above_factor}: must be > 1")


def difficulty_values(params: EnvParams) -> np.ndarray:
    """(..., 3) [roughness, pit gap hi, stump height hi] (absent: 0) of (batched) params."""
    f = np.asarray(terrain.feature_vector(params))
    return f[..., [0, 2, 4]]


def above_threshold(params: EnvParams) -> np.ndarray:
    """(..., 3) bool: which of roughness, pit gap, stump height is at or above its threshold."""
    return difficulty_values(params) >= np.asarray(THRESHOLDS)


def _range(key, hi_lo, hi_hi, lo_min):
    k1, k2 = jax.random.split(key)
    hi = jax.random.uniform(k1, hi_lo.shape, jnp.float32, hi_lo, hi_hi)
    lo = jax.random.uniform(k2, hi.shape, jnp.float32, lo_min, hi)
    return jnp.stack([lo, hi], -1)


def _category(key, n: int, n_above: int | None, above_factor: float) -> EnvParams:
    if n_above is None:
        return terrain.stack([terrain.flat()] * n)
    k_pick, k_r, k_p, k_s = jax.random.split(key, 4)
    rank = jnp.argsort(jnp.argsort(jax.random.uniform(k_pick, (n, 3)), axis=1), axis=1)
    above = rank < n_above  # (n, 3): exactly n_above True per row
    th = jnp.asarray(THRESHOLDS, jnp.float32)
    # per feature: [low, high) of the difficulty value, below vs above
    below_lo = jnp.asarray([terrain.ROUGHNESS_BOUNDS[0], terrain.PIT_BOUNDS[1][0],
                            terrain.STUMP_BOUNDS[1][0]], jnp.float32)
    lo = jnp.where(above, th, below_lo)
    hi = jnp.where(above, th * above_factor, th - _EPS)
    upper = jnp.asarray([terrain.ROUGHNESS_BOUNDS[1], terrain.PIT_BOUNDS[1][1],
                         terrain.STUMP_BOUNDS[1][1]], jnp.float32)
    hi = jnp.minimum(hi, upper)
    rough = jax.random.uniform(k_r, (n,), jnp.float32, lo[:, 0], hi[:, 0])
    pit = _range(k_p, lo[:, 1], hi[:, 1], terrain.PIT_BOUNDS[0][0])
    stump = _range(k_s, lo[:, 2], hi[:, 2], terrain.STUMP_BOUNDS[0][0])
    t, f = jnp.ones((n,), bool), jnp.zeros((n,), bool)
    return EnvParams(roughness=rough, pit_gap=pit, stump_height=stump,
                     stair_height=jnp.zeros((n, 2), jnp.float32),
                     stair_steps=jnp.zeros((n,), jnp.int32), has_roughness=t, has_pit=t,
                     has_stump=t, has_stair=f)


def generalisation_suite(cfg: SuiteConfig = SuiteConfig()) -> dict[str, EnvParams]:
    """{category: EnvParams [per_category]} for ``CATEGORIES``; the same for every call with the
    same config (fixed key)."""
    key = jax.random.PRNGKey(cfg.seed)
    out = {}
    for i, name in enumerate(CATEGORIES):
        envs = _category(jax.random.fold_in(key, i), cfg.per_category, N_ABOVE[name],
                         float(cfg.above_factor))
        out[name] = jax.tree.map(np.asarray, envs)
    return out


# --------------------------------------------------------------------------------------------------
# Local suites
# --------------------------------------------------------------------------------------------------


def params_from_features(features) -> EnvParams:
    """EnvParams [...] from feature vectors (..., 8) (``terrain.feature_vector``;
    final_population.npz stores them): a range feature (and stairs) is present when its upper
    entry is > 0; roughness is always present (absent roughness and roughness 0 give the same
    terrain)."""
    f = np.asarray(features, np.float32)
    return EnvParams(roughness=f[..., 0], pit_gap=f[..., 1:3], stump_height=f[..., 3:5],
                     stair_height=f[..., 5:7], stair_steps=np.rint(f[..., 7]).astype(np.int32),
                     has_roughness=np.ones(f.shape[:-1], bool), has_pit=f[..., 2] > 0,
                     has_stump=f[..., 4] > 0, has_stair=f[..., 7] > 0)


def offset_mutate(key: jax.Array, params: EnvParams) -> EnvParams:
    """One local-suite mutation of one (unbatched) environment: a uniformly chosen feature among
    ``LOCAL_FEATURES`` gets its offset added (see the module docstring). Jittable, vmappable."""
    feature = jax.random.randint(key, (), 0, len(LOCAL_FEATURES))

    def rough(p):
        r0 = jnp.where(p.has_roughness, p.roughness, 0.0)
        r = jnp.clip(r0 + LOCAL_OFFSETS[0], *terrain.ROUGHNESS_BOUNDS)
        return p.replace(roughness=r.astype(jnp.float32), has_roughness=jnp.bool_(True))

    def ranged(field, has_field, bounds, offset):
        def fn(p):
            v0 = jnp.where(getattr(p, has_field), getattr(p, field), 0.0)
            v = jnp.stack([jnp.clip(v0[0] + offset, *bounds[0]),
                           jnp.clip(v0[1] + offset, *bounds[1])]).astype(jnp.float32)
            return p.replace(**{field: v, has_field: jnp.bool_(True)})
        return fn

    def stair(p):
        q = ranged("stair_height", "has_stair", terrain.STAIR_BOUNDS, LOCAL_OFFSETS[3])(p)
        steps = jnp.where(p.has_stair, p.stair_steps, terrain.STAIR_STEPS_FIRST)
        return q.replace(stair_steps=steps.astype(jnp.int32))

    branches = (rough, ranged("pit_gap", "has_pit", terrain.PIT_BOUNDS, LOCAL_OFFSETS[1]),
                ranged("stump_height", "has_stump", terrain.STUMP_BOUNDS, LOCAL_OFFSETS[2]), stair)
    return jax.lax.switch(feature, branches, params)


@jax.jit
def _mutate_times(keys, params, times):
    def one(key, p, n):
        def body(i, carry):
            return offset_mutate(jax.random.fold_in(key, i), carry)
        return jax.lax.fori_loop(0, n, body, p)
    return jax.vmap(one, (0, 0, None))(keys, params, times)


def local_suite(envs: EnvParams, counts=LOCAL_COUNTS, per_class: int = 10,
                seed: int = LOCAL_SEED) -> dict[int, tuple[EnvParams, np.ndarray]]:
    """{k: (EnvParams [per_class], sources (per_class,) int)} for every k in ``counts``: the run's
    environments ``envs`` [n] (batched) mutated k times; ``sources[i]`` is the index in ``envs``
    environment i came from (so a caller can score it with that environment's population)."""
    envs = jax.tree.map(np.asarray, envs)
    n = int(np.shape(envs.roughness)[0])
    if n < 1:
        raise ValueError("local_suite: no environments given")
    key = jax.random.PRNGKey(seed)
    perm = np.asarray(jax.random.permutation(jax.random.fold_in(key, 10_000), n))
    sources = np.resize(perm, per_class).astype(np.int64)
    base = jax.tree.map(lambda x: x[sources], envs)
    out = {}
    for k in counts:
        keys = jax.random.split(jax.random.fold_in(key, int(k)), per_class)
        mutated = _mutate_times(keys, base, jnp.int32(k))
        out[int(k)] = (jax.tree.map(np.asarray, mutated), sources)
    return out
