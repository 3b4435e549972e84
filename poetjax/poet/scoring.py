"""Scoring: a population's score in an environment, and every population scored in every
environment of a batch (``cross_score``), shared by the transfer and the creation steps.

``score`` of a population in an environment = the best fresh ``eval_fn`` fitness (mean of
``ga.rollouts`` rollouts) among its ``score_top_k`` individuals ranked by stored fitness (default:
the whole population); with ES the mean's fresh fitness (one evaluation).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from poetjax import ga, optimizers
from poetjax.ga import EvalFn
from poetjax.poet.config import POETConfig
from poetjax.poet.slots import compact, expand, take as _take, where as _where
from poetjax.terrain import EnvParams


def score(key: jax.Array, pop: ga.Population, env_params: EnvParams, cfg: POETConfig,
          eval_fn: EvalFn) -> tuple[jax.Array, jax.Array]:
    """Score of one population in one environment: (best fresh fitness () float32, evaluations ()).

    GA: freshly evaluates the ``cfg.score_k`` individuals with the highest stored fitness (all of
    them by default) with one ``eval_fn`` call and returns the best result (NaN counts as -inf).
    ES: the mean's fresh fitness (1 evaluation). See ``optimizers``.
    """
    opt, _ = optimizers.of(cfg)
    return opt.score(key, pop, env_params, eval_fn, cfg.score_k)


class CrossResult(NamedTuple):
    """Every population slot scored in every environment slot of a batch (``_cross_score``).

    scores (Ne, Mp) direct scores (-inf where either is masked); best_score, incumbent_score (Ne,);
    best_src (Ne,) int32 slot of the best candidate; best_proposal (Ne,) bool (the best is a
    proposal-trained copy); best_pop [Ne] Population (a copy of the best candidate); evaluations ().
    """

    scores: jax.Array
    best_score: jax.Array
    best_src: jax.Array
    best_proposal: jax.Array
    best_pop: ga.Population
    incumbent_score: jax.Array
    evaluations: jax.Array


def _train_generations(key, pop, env, n, cfg, eval_fn):
    opt, ocfg = optimizers.of(cfg)

    def body(p, k):
        return opt.generation(k, p, env, ocfg, eval_fn)[0], None
    return jax.lax.scan(body, pop, jax.random.split(key, n))[0]


def _cross_score(key, pops, pop_mask, envs, env_mask, incumbent, cfg: POETConfig, eval_fn: EvalFn,
                 proposal: bool, capacity: int | None = None) -> CrossResult:
    """Score every population slot (``pops`` [Mp], masked by ``pop_mask``) in every environment slot
    (``envs`` [Ne], masked by ``env_mask``); ``incumbent`` (Ne,) is the slot whose direct score is the
    environment's incumbent (-1: none).

    ``lax.map`` over environments, each a ``lax.cond`` (masked environments cost nothing) around
    one vmapped scoring of all population slots, so the work is ``n_env x Mp`` scorings, not
    ``Ne x Mp``. The best candidate is picked per environment (first maximum: direct before
    proposal, lower slot first), so only one population per environment is returned.
    ``capacity`` (static, >= the active population count; default Mp): only that many population
    slots, the active ones first (``slots.compact``), are computed; each keeps its slot's key, so
    the scores draw the full computation's random numbers (the stand-in fitness's values are the
    same; the physics' round-off is not: docs/design.md, "Active slots only").
    """
    ne, mp = env_mask.shape[0], pop_mask.shape[0]
    neg = jnp.full((mp,), -jnp.inf, jnp.float32)
    idx = compact(pop_mask, mp if capacity is None else capacity)
    sub, sub_mask = _take(pops, idx), pop_mask[idx]
    pos = jnp.zeros((mp,), jnp.int32).at[idx].set(jnp.arange(idx.shape[0], dtype=jnp.int32))

    def scores(k, ps, env):
        """(Mp,) scores of the computed slots ``ps`` (slot keys from ``k``), -inf elsewhere."""
        s = jax.vmap(lambda kk, p: score(kk, p, env, cfg, eval_fn)[0])(
            jax.random.split(k, mp)[idx], ps)
        return expand(jnp.where(sub_mask, s, -jnp.inf), idx, mp, -jnp.inf)

    def one_env(args):
        kj, env, on, inc = args

        def run(_):
            k_dir, k_train, k_prop = jax.random.split(kj, 3)
            s = scores(k_dir, sub, env)
            if proposal:
                trained = jax.vmap(lambda kk, p: _train_generations(
                    kk, p, env, cfg.proposal_generations, cfg, eval_fn))(
                    jax.random.split(k_train, mp)[idx], sub)
                sp = scores(k_prop, trained, env)
                allv = jnp.concatenate([s, sp])
                b = jnp.argmax(allv).astype(jnp.int32)
                is_prop = b >= mp
                src = jnp.where(is_prop, b - mp, b)
                best_pop = _where(is_prop, _take(trained, pos[src]), _take(pops, src))
                best = allv[b]
            else:
                src = jnp.argmax(s).astype(jnp.int32)
                is_prop = jnp.bool_(False)
                best_pop = _take(pops, src)
                best = s[src]
            inc_s = jnp.where(inc >= 0, s[jnp.clip(inc, 0, mp - 1)], -jnp.inf)
            return s, best, src, is_prop, best_pop, inc_s

        def skip(_):
            return (neg, jnp.float32(-jnp.inf), jnp.int32(-1), jnp.bool_(False), _take(pops, 0),
                    jnp.float32(-jnp.inf))

        return jax.lax.cond(on, run, skip, None)

    keys = jax.random.split(key, ne)
    s, best, src, is_prop, best_pop, inc_s = jax.lax.map(one_env, (keys, envs, env_mask, incumbent))
    opt, ocfg = optimizers.of(cfg)
    best_pop = jax.vmap(lambda p: opt.reset(p, ocfg))(best_pop)  # a copied agent (ES: fresh Adam)
    per_pair = cfg.score_k + (opt.evaluations_per_generation(ocfg) * cfg.proposal_generations
                              + cfg.score_k if proposal else 0)
    n_evals = (env_mask.sum(dtype=jnp.int32) * pop_mask.sum(dtype=jnp.int32) * per_pair)
    return CrossResult(scores=s, best_score=best, best_src=src, best_proposal=is_prop,
                       best_pop=best_pop, incumbent_score=inc_s, evaluations=n_evals)


_cross_score_jit = jax.jit(_cross_score, static_argnames=("cfg", "eval_fn", "proposal", "capacity"))
