"""Several independent runs of one method in one program: states stacked on a leading seed axis.

All seeds advance in lockstep, so their generation counters agree; the counter is kept unbatched
so POET's Python dispatch on the schedule (``transfer_every``, ``create_every``: 5 and 40 by
default) still runs each piece only when due, for every seed at once.

Two ways to batch (``MODES``):

* ``"map"`` (default): ``lax.map`` over seeds inside one jitted program (one per POET schedule:
  plain, transfer, creation), the generation traced. Each seed runs its lone computation at its
  lone batch sizes, so it is bit-identical to that seed run alone (tested with the real physics
  for the Static curriculum and with the stand-in evaluation for POET).
* ``"vmap"``: the seed axis is vectorised, so the physics runs S x P x R walkers at once (better
  accelerator utilisation). Exact for the search logic, but XLA emits the batched physics
  differently for a different batch size (seen on CPU: 128 vs 256 walkers differ in the last bit
  of the link inertias), so real-physics seeds agree with their lone runs only to float32 round-off,
  which chaotic episodes then amplify. Use it for throughput, not for reproducing a lone run.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from poetjax import methods

MODES = ("map", "vmap")


def init(method, keys: jax.Array, cfg):
    """Stacked initial states for keys (S, 2): ``method`` is a ``methods.METHODS`` entry, name or
    namespace (poet, curricula.Static or RRI)."""
    method = methods.entry(method)
    return stack([method.init(k, cfg) for k in keys])


def stack(states):
    """States of one method and config (a list) stacked on a new leading seed axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *states)


def step(method, states, cfg, eval_fn, mode: str = "map"):
    """One generation of every seed: states with a leading seed axis -> (states, metrics (S, ...))."""
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r} is invalid: must be one of {MODES}")
    method = methods.entry(method)
    gen = states.generation
    if gen.ndim:  # stacked by ``init``: every seed is at the same generation
        gen = gen[0]
    if mode == "vmap":
        states = states.replace(generation=gen)
        axes = jax.tree.map(lambda _: 0, states).replace(generation=None)
        return jax.vmap(lambda s: method.step(s, cfg, eval_fn), in_axes=(axes,),
                        out_axes=(axes, 0))(states)
    dispatch = method.schedule(states, cfg)
    n = jax.tree.leaves(states)[0].shape[0]
    states = states.replace(generation=jnp.broadcast_to(gen, (n,)))
    if not method.split(dispatch):
        return _mapped("step", method, cfg, eval_fn, dispatch)(states)
    states, t_info, c_info = _mapped("periodic", method, cfg, eval_fn, dispatch)(states)
    second = method.impl.training_dispatch(states, dispatch, cfg)  # the most active over seeds
    return _mapped("finish", method, cfg, eval_fn, second)(states, t_info, c_info)


@functools.lru_cache(maxsize=64)
def _mapped(piece: str, method, cfg, eval_fn, dispatch):
    """The jitted ``lax.map`` over seeds of one of ``method``'s programs for one schedule (POET:
    which periodic pieces run): ``piece`` "step", a whole generation, or a split step's "periodic"
    and "finish" (``method.impl``); compiled once per run and schedule, the generation traced."""
    fn = method.step if piece == "step" else getattr(method.impl, piece)
    return jax.jit(lambda *xs: jax.lax.map(lambda a: fn(*a, cfg, eval_fn, dispatch), xs))


def unstack(states, i: int):
    """Seed i's state (generation counter shared by all seeds)."""
    gen = states.generation
    return jax.tree.map(lambda x: x[i], states.replace(generation=None)).replace(
        generation=gen if gen.ndim == 0 else gen[i])
