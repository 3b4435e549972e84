"""The transfer step: every active population is tried in every active environment, and a pair
takes a whole copy of a strictly better one (paper §2.1; direct transfer, optionally proposal)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from poetjax.ga import EvalFn
from poetjax.poet import archive as archive_lib
from poetjax.poet.config import POETConfig
from poetjax.poet.scoring import CrossResult, _cross_score_jit
from poetjax.poet.slots import where as _where
from poetjax.poet.state import POETState


def _empty_transfer_info(cfg: POETConfig) -> dict:
    return {"transfers": jnp.int32(0), "transfer_src": jnp.full((cfg.max_pairs,), -1, jnp.int32),
            "transfer_proposal": jnp.zeros((cfg.max_pairs,), bool)}


def _mark_solved(state: POETState, cfg: POETConfig) -> POETState:
    """Record, once, the generation at which each admitted (non-root) environment whose pair now
    scores ``>= repro_threshold`` is first solved (``archive.mark_solved``); updates ANNECS."""
    solved = state.active & (state.score >= cfg.repro_threshold)
    return state.replace(archive=archive_lib.mark_solved(state.archive, state.env_id, solved,
                                                         state.generation))


def _transfer_apply(state: POETState, cross: CrossResult, cfg: POETConfig):
    act = state.active
    replace = act & (cross.best_score > cross.incumbent_score)
    new_score = jnp.where(act, jnp.where(replace, cross.best_score, cross.incumbent_score),
                          state.score)
    state = state.replace(pop=_where(replace, cross.best_pop, state.pop), score=new_score,
                          evals_transfer=state.evals_transfer + cross.evaluations)
    state = _mark_solved(state, cfg)
    src_ids = jnp.where(replace, state.env_id[jnp.clip(cross.best_src, 0, cfg.max_pairs - 1)], -1)
    info = {"transfers": replace.sum(dtype=jnp.int32), "transfer_src": src_ids.astype(jnp.int32),
            "transfer_proposal": replace & cross.best_proposal}
    return state, info


_transfer_apply_jit = jax.jit(_transfer_apply, static_argnames=("cfg",))


def transfer(state: POETState, cfg: POETConfig, eval_fn: EvalFn,
             capacity: int | None = None) -> tuple[POETState, dict]:
    """Direct (optionally also proposal) transfer; returns (state, info).

    Every active population is scored in every active environment (one ``_cross_score`` call).
    For each environment the best candidate, incumbent included, is found; the pair's population is
    replaced by a whole copy of it only if it scored STRICTLY higher than the incumbent in this same
    evaluation. The pair's ``score`` becomes the score of the population it now holds; ANNECS is
    updated. info: transfers () int32 (how many pairs got a new population), transfer_src (M,) env
    id of the source population (-1: kept), transfer_proposal (M,) bool.
    Jittable (cfg and eval_fn static); called eagerly it runs as two jitted pieces so that the
    expensive scoring compiles once and is shared with ``create_environments`` when
    ``num_children == max_pairs``. ``capacity``: population slots computed (``_cross_score``).
    """
    key, sub = jax.random.split(state.key)
    m = cfg.max_pairs
    cross = _cross_score_jit(sub, state.pop, state.active, state.env, state.active,
                             jnp.arange(m, dtype=jnp.int32), cfg=cfg, eval_fn=eval_fn,
                             proposal=bool(cfg.proposal_transfer), capacity=capacity)
    return _transfer_apply_jit(state.replace(key=key), cross, cfg=cfg)
