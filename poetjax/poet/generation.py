"""One POET generation (``step``): the periodic transfer and creation, then one optimiser
generation for every active pair (``train_step``), and the generation's metrics (``_summary``).

``schedule(g, cfg)`` says which periodic pieces run in the step from ``g`` completed generations;
the caller that knows ``g`` outside any trace passes it to ``step`` as ``dispatch``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from poetjax import ga, optimizers, terrain
from poetjax.checks import is_traced
from poetjax.ga import EvalFn
from poetjax.ordered import ordered_sum
from poetjax.poet.config import POETConfig
from poetjax.poet.creation import INT32_MAX, _empty_create_info, create_environments
from poetjax.poet.slots import where as _where
from poetjax.poet.state import POETState, evaluations
from poetjax.poet.transfers import _empty_transfer_info, transfer


def train_step(state: POETState, cfg: POETConfig, eval_fn: EvalFn) -> tuple[POETState, ga.GenStats]:
    """One GA (or ES) generation for every active pair, one vmapped ``generation`` over all M slots.

    Inactive slots are computed (fixed shapes) but their population is left unchanged and their
    evaluations are not counted. Increments ``generation``. Returns the GenStats batched [M]
    (meaningless on inactive slots).
    """
    key, sub = jax.random.split(state.key)
    keys = jax.random.split(sub, cfg.max_pairs)
    opt, ocfg = optimizers.of(cfg)
    new_pop, stats = jax.vmap(lambda k, p, e: opt.generation(k, p, e, ocfg, eval_fn))(
        keys, state.pop, state.env)
    act = state.active
    n = jnp.sum(jnp.where(act, stats.evaluations, 0), dtype=jnp.int32)
    return state.replace(
        pop=_where(act, new_pop, state.pop),
        train_best=jnp.where(act, stats.best_fitness, state.train_best),
        evals_train=state.evals_train + n,
        generation=state.generation + 1,
        key=key,
    ), stats


_train_step_jit = jax.jit(train_step, static_argnames=("cfg", "eval_fn"))


def _summary(state: POETState, stats: ga.GenStats, t_info: dict, c_info: dict, did_transfer,
             did_create, cfg: POETConfig) -> dict:
    act = state.active
    n = act.sum(dtype=jnp.int32)
    oldest = jnp.argmin(jnp.where(act, state.env_id, INT32_MAX))
    m = {
        "generation": state.generation,
        "evaluations": evaluations(state),
        "evals_train": state.evals_train, "evals_transfer": state.evals_transfer,
        "evals_mc": state.evals_mc,
        "active_pairs": n,
        "best_fitness": jnp.max(jnp.where(act, stats.best_fitness, -jnp.inf)),
        "nonfinite": jnp.sum(jnp.where(act, ga.nonfinite_of(stats), 0), dtype=jnp.int32),
        "mean_fitness": ordered_sum(jnp.where(act, stats.mean_fitness, 0.0)) / jnp.maximum(n, 1),
        "diversity": stats.diversity[oldest], "diversity_env_id": state.env_id[oldest],
        "best_score": jnp.max(jnp.where(act, state.score, -jnp.inf)),
        "annecs": state.archive.annecs, "archive_size": state.archive.count,
        "did_transfer": jnp.asarray(did_transfer, bool), "did_create": jnp.asarray(did_create, bool),
        "pair_active": act, "pair_env_id": state.env_id, "pair_parent_id": state.parent_id,
        "pair_score": state.score,
        "pair_train_best": jnp.where(act, stats.best_fitness, -jnp.inf),
        "pair_train_mean": jnp.where(act, stats.mean_fitness, -jnp.inf),
        "pair_diversity": jnp.where(act, stats.diversity, 0.0),
        "pair_features": terrain.feature_vector(state.env),
    }
    m.update(t_info)
    m.update(c_info)
    return m


_summary_jit = jax.jit(_summary, static_argnames=("cfg",))


def _due(g, cfg: POETConfig):
    """(transfer, create) due in the step from generation g (a Python int or a traced array)."""
    return (g > 0) & (g % cfg.transfer_every == 0), (g > 0) & (g % cfg.create_every == 0)


def schedule(generation: int, cfg: POETConfig) -> tuple[bool, bool]:
    """(transfer, create): which of the periodic pieces run in the step from ``generation``."""
    return tuple(bool(v) for v in _due(int(generation), cfg))


def step(state: POETState, cfg: POETConfig, eval_fn: EvalFn,
         dispatch: tuple[bool, bool] | None = None) -> tuple[POETState, dict]:
    """One POET generation (the order: ``poetjax.poet``'s docstring); returns (state, metrics).

    Called with a concrete state it dispatches in Python on ``state.generation`` to separately
    jitted pieces (a creation compiles only when it first happens); under ``jax.jit`` it uses
    ``lax.cond``, unless ``dispatch`` (``schedule(generation, cfg)``, known outside the trace)
    says which pieces run. metrics: a dict of arrays (scalars and per-slot (M,) / (M, 8) arrays,
    plus the transfer and creation info, zeros when they did not happen).
    """
    g = state.generation
    if dispatch is None and not is_traced(g):
        dispatch = schedule(g, cfg)
    traced = dispatch is None
    do_t, do_c = _due(g, cfg) if traced else (bool(v) for v in dispatch)

    def branch(pred, fn, empty, st):
        if not traced:
            return fn(st) if pred else (st, empty)
        return jax.lax.cond(pred, fn, lambda s: (s, empty), st)

    state, t_info = branch(do_t, lambda s: transfer(s, cfg, eval_fn), _empty_transfer_info(cfg), state)
    state, c_info = branch(do_c, lambda s: create_environments(s, cfg, eval_fn),
                           _empty_create_info(cfg), state)
    state, stats = _train_step_jit(state, cfg=cfg, eval_fn=eval_fn)
    return state, _summary_jit(state, stats, t_info, c_info, do_t, do_c, cfg=cfg)
