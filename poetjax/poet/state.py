"""``POETState``: the whole POET run state, one checkpointable pytree of fixed capacity.

``max_pairs`` (M) pair slots with an ``active`` mask, and the environment archive + lineage
(``poetjax.poet.archive.Archive``, C = ``archive_capacity`` rows) as a sub-pytree. Shapes never
change during a run, so every function compiles once.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from poetjax import ga, optimizers, terrain
from poetjax.poet import archive as archive_lib
from poetjax.poet.archive import Archive
from poetjax.poet.config import POETConfig
from poetjax.poet.slots import broadcast, pad_env, put
from poetjax.terrain import EnvParams


@flax.struct.dataclass
class POETState:
    """The whole POET run state. M = max_pairs, C = archive_capacity.

    env [M] EnvParams; pop [M] ga.Population (weights (M, P, 2720), legs (M, P, 8), fitness (M, P);
    with ``optimizer="es"`` an ``es.ESState`` [M], P = 1, with its optax state);
    active (M,) bool; env_id, parent_id (M,) int32 (-1: padding / root's parent); score,
    train_best (M,) float32 (-inf: not yet scored / trained); archive: ``Archive`` (C rows: feature
    vectors, EnvParams and lineage of every admitted environment, and ANNECS); generation () int32
    (completed generations); evals_train, evals_transfer, evals_mc () int32; key (2,) uint32.
    """

    env: EnvParams
    pop: ga.Population  # or es.ESState (cfg.optimizer == "es")
    active: jax.Array
    env_id: jax.Array
    parent_id: jax.Array
    score: jax.Array
    train_best: jax.Array
    archive: Archive
    generation: jax.Array
    evals_train: jax.Array
    evals_transfer: jax.Array
    evals_mc: jax.Array
    key: jax.Array


def init(key: jax.Array, cfg: POETConfig) -> POETState:
    """One flat root pair (id 0, in slot 0) with a fresh population; the archive holds the root.

    (Jitted internally: one small compilation instead of many eager ops.)
    """
    return _init_jit(key, terrain.flat(), cfg=cfg)


def _init(key: jax.Array, root: EnvParams, cfg: POETConfig) -> POETState:
    k_pop, k_state = jax.random.split(key)
    m = cfg.max_pairs
    opt, ocfg = optimizers.of(cfg)
    neg1_m = jnp.full((m,), -1, jnp.int32)
    return POETState(
        env=put(broadcast(pad_env(), m), 0, root),
        pop=put(broadcast(opt.pad(ocfg), m), 0, opt.init(k_pop, ocfg)),
        active=jnp.zeros((m,), bool).at[0].set(True),
        env_id=neg1_m.at[0].set(0), parent_id=neg1_m,
        score=jnp.full((m,), -jnp.inf, jnp.float32),
        train_best=jnp.full((m,), -jnp.inf, jnp.float32),
        archive=archive_lib.new(cfg.archive_capacity, root),
        generation=jnp.int32(0),
        evals_train=jnp.int32(0), evals_transfer=jnp.int32(0), evals_mc=jnp.int32(0),
        key=k_state,
    )


_init_jit = jax.jit(_init, static_argnames=("cfg",))


def evaluations(state) -> jax.Array:
    """Total evaluations () int32 spent so far (training + transfer + minimal-criterion checks)."""
    return state.evals_train + state.evals_transfer + state.evals_mc
