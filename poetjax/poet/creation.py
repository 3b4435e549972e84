"""Environment creation (paper §2.1): mutate eligible parents' environments, keep the children
that pass the difficulty criterion, admit the most novel into pair slots and the archive."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from poetjax import env_mutation, novelty, terrain
from poetjax.ga import EvalFn
from poetjax.poet import archive as archive_lib
from poetjax.poet.config import POETConfig
from poetjax.poet.scoring import CrossResult, _cross_score_jit
from poetjax.poet.slots import put as _put, take as _take
from poetjax.poet.state import POETState
from poetjax.terrain import EnvParams

INT32_MAX = np.iinfo(np.int32).max


class _Children(NamedTuple):
    env: EnvParams  # [N]
    features: jax.Array  # (N, 8)
    parent_slot: jax.Array  # (N,) int32
    valid: jax.Array  # (N,) bool: eligible parent exists and not a duplicate
    n_eligible: jax.Array  # () int32


def _empty_create_info(cfg: POETConfig) -> dict:
    n, a = cfg.num_children, cfg.max_admitted
    return {
        "eligible": jnp.int32(0), "children_valid": jnp.int32(0), "children_passed": jnp.int32(0),
        "admitted": jnp.int32(0), "removed": jnp.int32(0),
        "admitted_ids": jnp.full((a,), -1, jnp.int32), "removed_ids": jnp.full((a,), -1, jnp.int32),
        "child_parent": jnp.full((n,), -1, jnp.int32),
        "child_features": jnp.zeros((n, 8), jnp.float32),
        "child_valid": jnp.zeros((n,), bool), "child_passed": jnp.zeros((n,), bool),
        "child_score": jnp.full((n,), -jnp.inf, jnp.float32),
        "child_novelty": jnp.zeros((n,), jnp.float32),
    }


def _make_children(state: POETState, cfg: POETConfig):
    key, k_par, k_mut, k_eval = jax.random.split(state.key, 4)
    n = cfg.num_children
    eligible = state.active & (state.score > cfg.repro_threshold)
    any_eligible = eligible.any()
    parents = jax.random.categorical(k_par, jnp.where(eligible, 0.0, -jnp.inf), shape=(n,))
    parents = jnp.where(any_eligible, parents, 0).astype(jnp.int32)
    envs = jax.vmap(env_mutation.mutate)(jax.random.split(k_mut, n), _take(state.env, parents))
    feats = terrain.feature_vector(envs)
    arch = state.archive
    dup_archive = jax.vmap(lambda f: novelty.in_archive(f, arch.features, arch.mask))(feats)
    close = jnp.all(jnp.abs(feats[:, None, :] - feats[None, :, :]) <= novelty.SAME_ATOL, axis=-1)
    dup_earlier = jnp.any(close & jnp.tril(jnp.ones((n, n), bool), -1), axis=1)
    valid = any_eligible & ~dup_archive & ~dup_earlier
    children = _Children(env=envs, features=feats, parent_slot=parents, valid=valid,
                         n_eligible=eligible.sum(dtype=jnp.int32))
    return state.replace(key=key), children, k_eval


_make_children_jit = jax.jit(_make_children, static_argnames=("cfg",))


def _admit(state: POETState, children: _Children, cross: CrossResult, cfg: POETConfig):
    a_max = cfg.max_admitted
    gen = state.generation
    child_score = cross.best_score
    passed = children.valid & (child_score > cfg.mc_low) & (child_score < cfg.mc_high)
    arch = state.archive
    nov = jax.vmap(lambda f: novelty.novelty(f, arch.features, arch.mask, cfg.novelty_k))(
        children.features)
    order = jnp.argsort(jnp.where(passed, -nov, jnp.inf), stable=True)  # most novel passing first
    parent_ids = state.env_id[children.parent_slot]  # before any slot is overwritten
    admitted_ids, removed_ids = [], []
    s = state
    for a in range(a_max):
        c = order[a]
        do = passed[c] & archive_lib.has_room(s.archive)
        free = ~s.active
        has_free = free.any()
        slot = jnp.where(has_free, jnp.argmax(free),
                         jnp.argmin(jnp.where(s.active, s.env_id, INT32_MAX))).astype(jnp.int32)
        removing = do & ~has_free
        old_id = s.env_id[slot]
        new_id = s.archive.count
        grown = archive_lib.insert(s.archive, do, children.features[c], _take(children.env, c),
                                   parent_ids[c], gen, child_score[c])
        s = s.replace(
            env=_put(s.env, slot, _take(children.env, c), do),
            pop=_put(s.pop, slot, _take(cross.best_pop, c), do),
            active=s.active.at[slot].set(s.active[slot] | do),
            env_id=s.env_id.at[slot].set(jnp.where(do, new_id, old_id)),
            parent_id=s.parent_id.at[slot].set(jnp.where(do, parent_ids[c], s.parent_id[slot])),
            score=s.score.at[slot].set(jnp.where(do, child_score[c], s.score[slot])),
            train_best=s.train_best.at[slot].set(jnp.where(do, -jnp.inf, s.train_best[slot])),
            archive=archive_lib.mark_removed(grown, old_id, removing, gen),
        )
        admitted_ids.append(jnp.where(do, new_id, -1))
        removed_ids.append(jnp.where(removing, old_id, -1))
    s = s.replace(evals_mc=s.evals_mc + cross.evaluations)
    admitted_ids = jnp.stack(admitted_ids).astype(jnp.int32)
    removed_ids = jnp.stack(removed_ids).astype(jnp.int32)
    info = {
        "eligible": children.n_eligible,
        "children_valid": children.valid.sum(dtype=jnp.int32),
        "children_passed": passed.sum(dtype=jnp.int32),
        "admitted": (admitted_ids >= 0).sum(dtype=jnp.int32),
        "removed": (removed_ids >= 0).sum(dtype=jnp.int32),
        "admitted_ids": admitted_ids, "removed_ids": removed_ids,
        "child_parent": jnp.where(children.valid, parent_ids, -1).astype(jnp.int32),
        "child_features": children.features, "child_valid": children.valid,
        "child_passed": passed, "child_score": child_score.astype(jnp.float32),
        "child_novelty": jnp.where(passed, nov, 0.0).astype(jnp.float32),
    }
    return s, info


_admit_jit = jax.jit(_admit, static_argnames=("cfg",))


def create_environments(state: POETState, cfg: POETConfig, eval_fn: EvalFn,
                        capacity: int | None = None) -> tuple[POETState, dict]:
    """POET's environment-creation step; returns (state, info).

    1. Eligible parents: active pairs with ``score > repro_threshold``; none -> nothing happens (no
       evaluations).
    2. ``num_children`` children, each a ``env_mutation.mutate`` of a parent drawn uniformly with
       replacement among the eligible.
    3. Children identical (``novelty.in_archive``) to an archived environment, or to an earlier child
       of this batch, are dropped before any evaluation.
    4. Each remaining child is scored by every active population (``score``); it is paired with a
       whole copy of the best-scoring one (first on ties), taken before any admission.
    5. Difficulty criterion: ``mc_low < child score < mc_high`` (strict).
    6. Novelty of each passing child against the archive as it was before this step (k nearest);
       the most novel (ties: lower child index) are admitted, at most ``max_admitted`` and only while
       the archive has room. Each goes into a free slot, or else replaces the oldest active pair
       (smallest env id, which may be the root), whose lineage records its removal generation.
    7. Admitted children are appended to the archive (new env id = archive row).
    info holds per-child arrays (N,) and counts (see ``_empty_create_info``). ``capacity``:
    population slots computed in step 4 (``_cross_score``).
    """
    state, children, k_eval = _make_children_jit(state, cfg=cfg)
    cross = _cross_score_jit(k_eval, state.pop, state.active, children.env, children.valid,
                             jnp.full((cfg.num_children,), -1, jnp.int32), cfg=cfg,
                             eval_fn=eval_fn, proposal=False, capacity=capacity)
    return _admit_jit(state, children, cross, cfg=cfg)
