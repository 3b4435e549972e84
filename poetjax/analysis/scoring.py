"""A population's score in many environments, batched in one call.

The score of a population in an environment is POET's (``poetjax.poet.score`` with the whole
population): the best fresh ``eval_fn`` fitness (the mean of ``rollouts`` rollouts, 4 in the paper)
over its individuals, NaN counting as -inf. ``score_in_envs`` scores E environments, each with its
own population (so a POET run's pairs are each scored in their own environments), in one jitted
call per shape: the physics' EvalFn steps all their episodes through one queue (its ``in_envs``,
``evaluate.episodes_in_envs``), any other EvalFn (the stand-in) is vmapped over them.
``env_batch`` bounds memory by mapping over chunks of environments; ``score_in_envs_stored`` keeps
the scores on disk (``score_store``) for a report killed or run again.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from poetjax.analysis import score_store
from poetjax.devices import pad_rows
from poetjax.terrain import EnvParams


@functools.partial(jax.jit, static_argnames=("eval_fn", "env_batch"))
def _score(keys, weights, legs, envs, eval_fn, env_batch):
    in_envs = getattr(eval_fn, "in_envs", None)
    if in_envs is not None:  # the physics: every environment's episodes in one queue
        return _chunked(in_envs, (keys, weights, legs, envs), env_batch)

    def one(args):
        k, w, l, e = args
        return _best(eval_fn(k, w, l, e))

    return jax.lax.map(one, (keys, weights, legs, envs), batch_size=env_batch)


def _best(fitness):
    """The best of fitness (..., P), NaN counting as -inf."""
    f = jnp.asarray(fitness, jnp.float32)
    return jnp.where(jnp.isnan(f), -jnp.inf, f).max(-1)


def _chunked(in_envs, args, env_batch):
    """Scores (E,) by ``in_envs`` (keys, weights, legs, envs of E environments) -> fitness (E, P),
    ``env_batch`` environments per call (the last chunk padded with environment 0's inputs, cut
    back after), so the episodes' states of one chunk are in memory at a time."""
    e = int(args[0].shape[0])
    if env_batch >= e:
        return _best(in_envs(*args))
    chunks = jax.tree.map(lambda x: pad_rows(x, env_batch).reshape((-1, env_batch) + x.shape[1:]),
                          args)
    return jax.lax.map(lambda c: _best(in_envs(*c)), chunks).reshape(-1)[:e]


def _inputs(key, weights, legs, envs, env_batch):
    """(keys (E, 2), weights, legs, envs) as ``_score`` takes them, and the chunk size."""
    weights = jnp.asarray(weights, jnp.float32)
    legs = jnp.asarray(legs, jnp.float32)
    e = int(weights.shape[0])
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(e))
    batch = e if env_batch is None else max(1, min(int(env_batch), e))
    return (keys, weights, legs, jax.tree.map(jnp.asarray, envs)), batch


def score_in_envs(key: jax.Array, weights, legs, envs: EnvParams, eval_fn,
                  env_batch: int | None = None) -> np.ndarray:
    """Scores (E,) float32 of populations weights (E, P, 2720) / legs (E, P, 8) (one per
    environment) in envs [E]. Environment e is scored with ``fold_in(key, e)``'s rollouts, so two
    calls with the same key and suite use the same rollout keys (common random numbers across
    methods and runs).
    ``env_batch``: environments per vmapped chunk (None: all at once). Costs E * P evaluations."""
    args, batch = _inputs(key, weights, legs, envs, env_batch)
    return np.asarray(_score(*args, eval_fn=eval_fn, env_batch=batch))


def score_in_envs_stored(store, key: jax.Array, weights, legs, envs: EnvParams, eval_fn,
                         env_batch: int | None = None) -> tuple[np.ndarray, str]:
    """``score_in_envs`` through the file ``store`` (``score_store``): (scores, source). The
    scores are loaded when the file holds them for this very program, input and machine
    (source "stored"), else scored and written there (source "scored (<why not loaded>)");
    either way they equal ``score_in_envs``'s."""
    args, batch = _inputs(key, weights, legs, envs, env_batch)
    lowered = _score.lower(*args, eval_fn=eval_fn, env_batch=batch)
    want = score_store.digest(lowered.as_text(), args)
    found, why = score_store.load(store, want)
    if found is not None:
        return found, why
    s = np.asarray(_score(*args, eval_fn=eval_fn, env_batch=batch))  # jit reuses its program
    score_store.save(store, want, s)
    return s, f"scored ({why})"
