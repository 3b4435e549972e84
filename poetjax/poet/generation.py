"""One POET generation (``step``): the periodic transfer and creation, then one optimiser
generation for every active pair (``train_step``), and the generation's metrics (``_summary``).

``schedule(state, cfg)`` says which periodic pieces run in the step from ``state`` and how many pair
slots it computes (the active ones, rounded up to a power of two: ``capacity_for``); the caller that
knows the state outside any trace passes it to ``step`` as ``dispatch``. A creation's step is split
(``split``): ``periodic`` (transfer, creation), then ``finish`` (training, metrics) on the slots
active after it (``training_dispatch``), two programs for a runner.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from poetjax import ga, optimizers, terrain
from poetjax.checks import is_traced
from poetjax.ga import EvalFn
from poetjax.ordered import ordered_sum
from poetjax.poet.config import POETConfig
from poetjax.poet.creation import INT32_MAX, _empty_create_info, create_environments
from poetjax.poet.slots import compact, expand, take as _take, where as _where
from poetjax.poet.state import POETState, evaluations
from poetjax.poet.transfers import _empty_transfer_info, transfer


def train_step(state: POETState, cfg: POETConfig, eval_fn: EvalFn,
               capacity: int | None = None) -> tuple[POETState, ga.GenStats]:
    """One GA (or ES) generation for every active pair: one vmapped ``generation`` over
    ``capacity`` slots (static, >= the active count; default all M), the active ones first
    (``slots.compact``), each with its slot's key, so any capacity draws the same random numbers
    (and, with the stand-in fitness, gives the same values; the physics' batched round-off
    differs between capacities: docs/design.md, "Active slots only").

    Computed inactive slots (fixed shapes) keep their population and their evaluations are not
    counted. Increments ``generation``. Returns the GenStats batched [M] (meaningless on inactive
    slots).
    """
    key, sub = jax.random.split(state.key)
    m = cfg.max_pairs
    idx = compact(state.active, m if capacity is None else capacity)
    opt, ocfg = optimizers.of(cfg)
    part, stats = jax.vmap(lambda k, p, e: opt.generation(k, p, e, ocfg, eval_fn))(
        jax.random.split(sub, m)[idx], _take(state.pop, idx), _take(state.env, idx))
    new_pop = jax.tree.map(lambda full, x: full.at[idx].set(x), state.pop, part)
    stats = expand(stats, idx, m)
    act = state.active
    n = jnp.sum(jnp.where(act, stats.evaluations, 0), dtype=jnp.int32)
    return state.replace(
        pop=_where(act, new_pop, state.pop),
        train_best=jnp.where(act, stats.best_fitness, state.train_best),
        evals_train=state.evals_train + n,
        generation=state.generation + 1,
        key=key,
    ), stats


_train_step_jit = jax.jit(train_step, static_argnames=("cfg", "eval_fn", "capacity"))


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


def capacity_for(n: int, cfg: POETConfig) -> int:
    """Pair slots a step computes for ``n`` active pairs: the next power of two >= n, at most
    ``max_pairs`` (a few programs per run instead of one per count)."""
    c = 1
    while c < n:
        c *= 2
    return min(c, cfg.max_pairs)


def schedule(state: POETState, cfg: POETConfig) -> tuple[bool, bool, int]:
    """The ``dispatch`` of the step from concrete ``state`` (a leading seed axis allowed):
    (transfer, create, capacity): which periodic pieces run, and how many pair slots they and the
    training compute, ``capacity_for`` the active count. A creation's training takes the count
    after it (``split``)."""
    g = int(np.asarray(state.generation).reshape(-1)[0])
    do_t, do_c = (bool(v) for v in _due(g, cfg))
    return do_t, do_c, _active_capacity(state, cfg)


def _active_capacity(state: POETState, cfg: POETConfig) -> int:
    """``capacity_for`` the concrete state's active count (the most over a leading seed axis)."""
    return capacity_for(int(np.asarray(state.active).sum(axis=-1).max()), cfg)


def split(dispatch) -> bool:
    """Whether a runner runs the step of ``dispatch`` as two programs, ``periodic`` then
    ``finish``: a creation, whose admissions decide how many pair slots its training computes."""
    return dispatch is not None and bool(dispatch[1])


def training_dispatch(state: POETState, dispatch, cfg: POETConfig) -> tuple[bool, bool, int]:
    """``finish``'s dispatch after ``periodic``, from its concrete state (a seed axis allowed):
    ``dispatch`` with the capacity of the active count after the creation."""
    return bool(dispatch[0]), bool(dispatch[1]), _active_capacity(state, cfg)


def _pieces(state, cfg, eval_fn, dispatch, traced: bool):
    """(state, transfer info, creation info): the transfer and the creation, where due."""
    if traced:
        (do_t, do_c), cap = _due(state.generation, cfg), None
    else:
        do_t, do_c, cap = bool(dispatch[0]), bool(dispatch[1]), int(dispatch[2])
        if not is_traced(state.active) and int(state.active.sum()) > cap:
            raise ValueError(f"dispatch capacity = {cap} is below the {int(state.active.sum())} "
                             "active pairs: use schedule(state, cfg)")

    def branch(pred, fn, empty, st):
        if not traced:
            return fn(st) if pred else (st, empty)
        return jax.lax.cond(pred, fn, lambda s: (s, empty), st)

    state, t_info = branch(do_t, lambda s: transfer(s, cfg, eval_fn, cap),
                           _empty_transfer_info(cfg), state)
    state, c_info = branch(do_c, lambda s: create_environments(s, cfg, eval_fn, cap),
                           _empty_create_info(cfg), state)
    return state, t_info, c_info


def periodic(state: POETState, cfg: POETConfig, eval_fn: EvalFn, dispatch):
    """A split step's first program: its transfer and creation at ``dispatch``'s capacity;
    returns (state, transfer info, creation info) for ``finish``."""
    return _pieces(state, cfg, eval_fn, dispatch, traced=False)


def finish(state: POETState, t_info: dict, c_info: dict, cfg: POETConfig, eval_fn: EvalFn,
           dispatch) -> tuple[POETState, dict]:
    """A split step's second program: the training at ``dispatch``'s capacity
    (``training_dispatch``) and the generation's metrics; returns (state, metrics) as ``step``."""
    return _train_and_summarise(state, t_info, c_info, cfg, eval_fn, bool(dispatch[0]),
                                bool(dispatch[1]), int(dispatch[2]))


def _train_and_summarise(state, t_info, c_info, cfg, eval_fn, do_t, do_c, capacity):
    """The training at ``capacity`` (None: all M) and the generation's metrics."""
    state, stats = _train_step_jit(state, cfg=cfg, eval_fn=eval_fn, capacity=capacity)
    return state, _summary_jit(state, stats, t_info, c_info, do_t, do_c, cfg=cfg)


def step(state: POETState, cfg: POETConfig, eval_fn: EvalFn,
         dispatch: tuple[bool, bool, int] | None = None) -> tuple[POETState, dict]:
    """One POET generation (the order: ``poetjax.poet``'s docstring); returns (state, metrics).

    Called with a concrete state it dispatches in Python (``schedule(state, cfg)``) to separately
    jitted pieces (a creation compiles only when it first happens) and trains on the pairs active
    after the creation; under ``jax.jit`` it uses ``lax.cond`` and computes all M slots, unless
    ``dispatch`` (``schedule`` of the state, known outside the trace) says which pieces run and how
    many slots. One traced program cannot know a creation's admissions, so it trains on room for
    ``max_admitted`` more; the runners split that step in two instead (``split``). metrics: a dict
    of arrays (scalars and per-slot (M,) / (M, 8) arrays, plus the transfer and creation info,
    zeros when they did not happen).
    """
    if dispatch is None and not is_traced(state):
        dispatch = schedule(state, cfg)
    traced = dispatch is None
    state, t_info, c_info = _pieces(state, cfg, eval_fn, dispatch, traced)
    if traced:
        return _train_and_summarise(state, t_info, c_info, cfg, eval_fn,
                                    *_due(state.generation, cfg), None)
    if split(dispatch):
        if is_traced(state.active):
            n = int(dispatch[2]) + cfg.max_admitted
            dispatch = (dispatch[0], dispatch[1], capacity_for(min(cfg.max_pairs, n), cfg))
        else:
            dispatch = training_dispatch(state, dispatch, cfg)
    return finish(state, t_info, c_info, cfg, eval_fn, dispatch)
