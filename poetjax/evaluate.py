"""Batched episodes: a whole population x rollouts in one jitted, vmapped call.

``evaluate(key, weights (P, 2720), legs (P, 8), env_params)`` -> fitness (P,) = mean return of
``rollouts`` episodes per individual, each with fresh terrain and push. One while-loop steps the
whole batch in lockstep and stops as soon as every episode has ended; ended episodes are frozen.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp

from poetjax import env, policy

ROLLOUTS = 4


@flax.struct.dataclass
class EpisodeStats:
    """Per-episode results, each with the batch shape (P, R): return, length (env steps),
    fell/finished/nonfinite flags, deepest leg penetration before any fall (m), final hull x."""

    ret: jax.Array
    length: jax.Array
    fell: jax.Array
    finished: jax.Array
    nonfinite: jax.Array
    max_pen: jax.Array
    final_x: jax.Array


def _run(states: env.WalkerState, weights: jax.Array, max_steps: int) -> env.WalkerState:
    """Step batched states (P, R, ...) with per-individual weights (P, W) until all are done."""
    act = jax.vmap(jax.vmap(policy.apply, (None, 0)), (0, 0))
    stp = jax.vmap(jax.vmap(functools.partial(env.step, max_steps=max_steps)))

    def cond(s):
        return jnp.any(~s.done)

    def body(s):
        return stp(s, act(weights, s.obs))

    return jax.lax.while_loop(cond, body, states)


def episodes(key: jax.Array, weights: jax.Array, legs: jax.Array, env_params,
             rollouts: int = ROLLOUTS, max_steps: int = env.MAX_STEPS) -> EpisodeStats:
    """Episodes of every individual: weights (P, 2720), legs (P, 8), one env_params (unbatched)
    -> EpisodeStats with shape (P, rollouts)."""
    p = weights.shape[0]
    keys = jax.random.split(key, p * rollouts).reshape(p, rollouts, -1)
    reset = jax.vmap(jax.vmap(env.reset, (0, None, None)), (0, 0, None))
    states = reset(keys, legs, env_params)
    states = states.replace(done=states.done | (max_steps <= 0))
    s = _run(states, weights, max_steps)
    return EpisodeStats(ret=s.ret, length=s.t, fell=s.fell, finished=s.finished,
                        nonfinite=s.nonfinite, max_pen=s.max_pen, final_x=s.phys.q[..., 0])


def rollout(key: jax.Array, weights: jax.Array, legs: jax.Array, env_params,
            max_steps: int = env.MAX_STEPS):
    """One episode: weights (2720,), legs (8,) -> (return (), length () int32)."""
    st = episodes(key, weights[None], legs[None], env_params, 1, max_steps)
    return st.ret[0, 0], st.length[0, 0]


def evaluate(key: jax.Array, weights: jax.Array, legs: jax.Array, env_params,
             rollouts: int = ROLLOUTS, max_steps: int = env.MAX_STEPS) -> jax.Array:
    """Fitness (P,) = mean return over ``rollouts`` episodes; costs P evaluations."""
    return episodes(key, weights, legs, env_params, rollouts, max_steps).ret.mean(-1)


def make_eval_fn(rollouts: int = ROLLOUTS, max_steps: int = env.MAX_STEPS):
    """An ``EvalFn`` (key, weights (P, 2720), legs (P, 8), env_params) -> fitness (P,) with the
    rollout count and horizon fixed; hashable and stable per arguments so jit caches reuse it."""
    return _eval_fn(int(rollouts), int(max_steps))


@functools.lru_cache(maxsize=None)
def _eval_fn(rollouts_: int, max_steps: int):
    def eval_fn(key, weights, legs, env_params):
        return evaluate(key, weights, legs, env_params, rollouts_, max_steps)

    eval_fn.__name__ = f"eval_fn_r{rollouts_}_t{max_steps}"
    return eval_fn
