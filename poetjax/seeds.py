"""Several independent runs of one method in one program: states stacked on a leading seed axis.

All seeds advance in lockstep, so their generation counters agree; the counter is kept unbatched
(``in_axes``/``out_axes`` None) so POET's Python dispatch on the schedule (transfer every 5,
create every 40) still runs each piece only when due, now vmapped over seeds.
"""

from __future__ import annotations

import jax


def init(method, keys: jax.Array, cfg):
    """Stacked initial states for keys (S, 2): ``method`` is poet, curricula.Static or RRI."""
    return stack([method.init(k, cfg) for k in keys])


def stack(states):
    """States of one method and config (a list) stacked on a new leading seed axis."""
    return jax.tree.map(lambda *xs: jax.numpy.stack(xs), *states)


def step(method, states, cfg, eval_fn):
    """One generation of every seed: states with a leading seed axis -> (states, metrics (S, ...))."""
    gen = states.generation
    if gen.ndim:  # stacked by ``init``: every seed is at the same generation
        gen = gen[0]
    states = states.replace(generation=gen)
    axes = jax.tree.map(lambda _: 0, states).replace(generation=None)
    out_axes = (axes, 0)
    return jax.vmap(lambda s: method.step(s, cfg, eval_fn), in_axes=(axes,),
                    out_axes=out_axes)(states)


def unstack(states, i: int):
    """Seed i's state (generation counter shared by all seeds)."""
    gen = states.generation
    return jax.tree.map(lambda x: x[i], states.replace(generation=None)).replace(
        generation=gen if gen.ndim == 0 else gen[i])
