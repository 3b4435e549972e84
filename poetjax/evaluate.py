"""Batched episodes: a whole population x rollouts in one jitted, vmapped call.

``evaluate(key, weights (P, 2720), legs (P, 8), env_params)`` -> fitness (P,) = mean return of
``rollouts`` episodes per individual, each with fresh terrain and push. On an accelerator one
while-loop steps the whole batch in lockstep and stops as soon as every episode has ended (ended
episodes are frozen); on a CPU, where a frozen walker costs as much as a live one, the episodes go
through a queue of ``CPU_SLOTS`` slots per device that start the next episode as one ends
(``_run_queue``), so an evaluation costs about the summed length of its episodes.
``episodes_in_envs`` runs E populations, each in its own environment, through one such queue
(the report's suites).

Inputs are validated where they enter: called with concrete arrays (not under ``jit`` / ``vmap``),
``episodes`` / ``evaluate`` / ``rollout`` check shapes, leg sizes (``morphology.validate``), the
environment parameters (``terrain.validate``), finiteness of the weights, ``rollouts`` and
``max_steps``, raising ValueError naming the field, the value and the allowed range. Traced calls are
not checked (the checks need concrete values).

Non-finite physics is contained by ``env``: an episode whose state would become NaN/inf is frozen
at its last finite state and ends with the fall penalty (-100), ``EpisodeStats.nonfinite`` is set,
and the other episodes of the batch are unaffected. ``make_eval_fn(...).with_nonfinite`` reports
the count per individual (the GA sums it into ``GenStats.nonfinite``).
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from poetjax import devices as devices_
from poetjax import env, morphology, policy, terrain
from poetjax.checks import is_traced
from poetjax.ordered import ordered_mean

ROLLOUTS = 4
# on a CPU an evaluation steps its episodes through a queue of this many slots per device
# (``_run_queue``); accelerators step all of them in lockstep (docs/design.md, "Episode queue")
CPU_SLOTS = 128


@flax.struct.dataclass
class EpisodeStats:
    """Per-episode results, each with the batch shape (P, R): return, length (env steps),
    fell/finished/nonfinite flags, deepest penetration (m, past the contact skin) of a leg-box corner
    into the ground (max_pen) and of a terrain corner into a leg box (max_vpen), largest joint-limit
    overshoot (rad, from env.LIMIT_GRACE on) before any fall, final hull x."""

    ret: jax.Array
    length: jax.Array
    fell: jax.Array
    finished: jax.Array
    nonfinite: jax.Array
    max_pen: jax.Array
    max_vpen: jax.Array
    max_limit: jax.Array
    final_x: jax.Array


def _run(states: env.WalkerState, weights: jax.Array, max_steps: int) -> env.WalkerState:
    """Step batched states (P, R, ...) with per-individual weights (P, W) until all are done."""
    act = jax.vmap(jax.vmap(policy.apply, (None, 0)), (0, 0))
    stp = jax.vmap(jax.vmap(functools.partial(env.step, max_steps=max_steps)))

    def cond(s):
        return jnp.any(~s.done)

    mats = jax.vmap(policy.unflatten)(weights)  # (P, 24, 40), (P, 40, 40), (P, 40, 4): split once

    def body(s):
        return stp(s, act(mats, s.obs))

    return jax.lax.while_loop(cond, body, states)


def check_inputs(weights, legs, env_params, rollouts=ROLLOUTS, max_steps=env.MAX_STEPS) -> None:
    """Validate concrete ``episodes`` inputs; ValueError naming the field, value and allowed range.

    Traced values (inside ``jit`` / ``vmap``) are skipped; so are ``rollouts`` / ``max_steps`` when
    they are not Python / numpy ints (e.g. traced).
    """
    for name, v, lo in (("rollouts", rollouts, 1), ("max_steps", max_steps, 0)):
        if isinstance(v, (bool, np.bool_)) or (isinstance(v, (int, np.integer)) and v < lo):
            raise ValueError(f"{name} = {v!r} is invalid: must be an int >= {lo}")
    if is_traced((weights, legs, env_params)):
        return
    w = np.asarray(weights)
    if w.ndim != 2 or w.shape[1] != policy.NUM_WEIGHTS:
        raise ValueError(f"weights: shape {w.shape} is invalid: must be (P, {policy.NUM_WEIGHTS})")
    if not np.issubdtype(w.dtype, np.floating) and not np.issubdtype(w.dtype, np.integer):
        raise ValueError(f"weights: dtype {w.dtype} is invalid: must be a real number type")
    bad = ~np.isfinite(w)
    if bad.any():
        i, j = map(int, np.argwhere(bad)[0])
        raise ValueError(f"weights[{i}, {j}] = {w[i, j]} is invalid: must be finite")
    l = np.asarray(legs)
    if l.shape != (w.shape[0], morphology.NUM_LEG_PARAMS):
        raise ValueError(f"legs: shape {l.shape} is invalid: must be (P, 8) = "
                         f"({w.shape[0]}, {morphology.NUM_LEG_PARAMS}) to match weights")
    morphology.validate(l)
    if not isinstance(env_params, terrain.EnvParams):
        raise ValueError(f"env_params: {type(env_params).__name__} is invalid: must be a "
                         f"terrain.EnvParams")
    if np.ndim(env_params.roughness) != 0:
        raise ValueError(f"env_params: batched (roughness shape {np.shape(env_params.roughness)}) "
                         f"is invalid: must be one unbatched environment")
    terrain.validate(env_params)


def _stats(s: env.WalkerState) -> EpisodeStats:
    return EpisodeStats(ret=s.ret, length=s.t, fell=s.fell, finished=s.finished,
                        nonfinite=s.nonfinite, max_pen=s.max_pen, max_vpen=s.max_vpen,
                        max_limit=s.max_limit, final_x=s.phys.q[..., 0])


def _run_queue(states: env.WalkerState, owner: jax.Array, weights: jax.Array, slots: int,
               max_steps: int) -> EpisodeStats:
    """Episodes (E,) from their initial states, stepped ``slots`` at a time: a slot whose episode
    ends takes the next unstarted one (in index order), so the loop's cost follows the episodes'
    summed length, not E times the longest. ``owner`` (E,) is each episode's row of weights (P, W).
    Each episode is the same computation as in lockstep; returns its stats (E,)."""
    e = owner.shape[0]
    act = jax.vmap(policy.apply)
    stp = jax.vmap(functools.partial(env.step, max_steps=max_steps))
    take = lambda tree, idx: jax.tree.map(lambda x: x[idx], tree)
    mats = jax.vmap(policy.unflatten)(weights)  # split once, gathered per step
    slot_ep = jnp.arange(slots, dtype=jnp.int32)
    out = jax.tree.map(jnp.zeros_like, _stats(states))

    def cond(c):
        return jnp.any(c[2])

    def body(c):
        s, ep, live, nxt, out = c
        s = stp(s, act(tuple(m[owner[ep]] for m in mats), s.obs))
        ended = live & s.done

        def on_end(s, ep, out):  # record the ended episodes, refill their slots
            dst = jnp.where(ended, ep, e)  # out of range: dropped
            out = jax.tree.map(lambda o, v: o.at[dst].set(v, mode="drop"), out, _stats(s))
            new_ep = nxt + jnp.cumsum(ended, dtype=jnp.int32) - 1
            refill = ended & (new_ep < e)
            fresh = take(states, jnp.minimum(new_ep, e - 1))
            s = jax.tree.map(lambda f, o: jnp.where(
                refill.reshape(refill.shape + (1,) * (o.ndim - 1)), f, o), fresh, s)
            return s, jnp.where(refill, new_ep, ep), out, refill

        # most steps end no episode: skipping the bookkeeping then is ≈ 9 % of a walking
        # population's evaluation (docs/design.md, "Episode queue"); the same values either way
        s, ep, out, refill = jax.lax.cond(ended.any(), on_end,
                                          lambda s, ep, out: (s, ep, out, jnp.zeros_like(ended)),
                                          s, ep, out)
        return s, ep, (live & ~ended) | refill, nxt + ended.sum(dtype=jnp.int32), out

    c = (take(states, slot_ep), slot_ep, jnp.ones(slots, bool), jnp.int32(slots), out)
    return jax.lax.while_loop(cond, body, c)[4]


def check_slots(slots) -> None:
    """``slots`` must be None (the platform's rule) or an int >= 1; ValueError otherwise."""
    if slots is not None and (isinstance(slots, (bool, np.bool_))
                              or not isinstance(slots, (int, np.integer)) or slots < 1):
        raise ValueError(f"slots = {slots!r} is invalid: must be None or an int >= 1")


def queue_slots(episodes_: int, slots: int | None = None) -> int:
    """Slots for ``episodes_`` episodes on one device: ``slots`` if given, else CPU_SLOTS on a CPU
    and all of them elsewhere; never more than the episodes (then: lockstep)."""
    check_slots(slots)
    if slots is None:
        slots = CPU_SLOTS if jax.default_backend() == "cpu" else episodes_
    return max(1, min(int(slots), episodes_))


def _initial(keys, legs, env_params, max_steps: int, env_axis=None):
    """Initial states (P, R) from per-episode keys (P, R, 2), legs (P, 8) and one env_params
    (``env_axis`` 0: one per row, [P]): the reset step is the loop's first iteration; with
    ``max_steps`` <= 0 every episode is done before it starts."""
    init = jax.vmap(jax.vmap(env.init, (0, None, None)), (0, 0, env_axis))
    states = init(keys, legs, env_params)
    return states.replace(done=states.done | (max_steps <= 0))


def _queued(states, weights, slots: int, max_steps: int) -> EpisodeStats:
    """The (P, R) episodes of ``states`` through a queue of ``slots`` flat slots
    (``_run_queue``); EpisodeStats (P, R)."""
    p, r = states.done.shape
    flat = jax.tree.map(lambda x: x.reshape((p * r,) + x.shape[2:]), states)
    owner = jnp.repeat(jnp.arange(p, dtype=jnp.int32), r)
    st = _run_queue(flat, owner, weights, slots, max_steps)
    return jax.tree.map(lambda x: x.reshape((p, r) + x.shape[1:]), st)


def _episodes(keys, weights, legs, env_params, max_steps: int,
              slots: int | None = None, env_axis=None) -> EpisodeStats:
    """Episodes from per-episode keys (P, R, 2): the unvalidated core of ``episodes`` (and, with
    ``env_axis`` 0, of ``episodes_in_envs``: env_params [P], one per row). With fewer slots
    (``queue_slots``) than the P * R episodes they go through a queue (``_queued``)."""
    p, r = keys.shape[:2]
    states = _initial(keys, legs, env_params, max_steps, env_axis)
    n = queue_slots(p * r, slots)
    if n == p * r:
        return _stats(_run(states, weights, max_steps))
    return _queued(states, weights, n, max_steps)


def episodes(key: jax.Array, weights: jax.Array, legs: jax.Array, env_params,
             rollouts: int = ROLLOUTS, max_steps: int = env.MAX_STEPS,
             devices: int = 1, slots: int | None = None) -> EpisodeStats:
    """Episodes of every individual: weights (P, 2720), legs (P, 8), one env_params (unbatched)
    -> EpisodeStats with shape (P, rollouts). Concrete inputs are validated (``check_inputs``).
    ``devices`` > 1 splits the individuals over that many devices (``devices.split_rows``): the
    same keys and episodes, compiled per share (float32 round-off may differ from one device).
    ``slots``: episodes stepped at once per device (None: ``queue_slots``'s platform rule)."""
    check_inputs(weights, legs, env_params, rollouts, max_steps)
    check_slots(slots)
    p = weights.shape[0]
    keys = jax.random.split(key, p * rollouts).reshape(p, rollouts, -1)
    run = devices_.split_rows(functools.partial(_episodes, max_steps=max_steps, slots=slots),
                              devices, 3)
    return run(keys, weights, legs, env_params)


def episodes_in_envs(keys: jax.Array, weights: jax.Array, legs: jax.Array, envs,
                     rollouts: int = ROLLOUTS, max_steps: int = env.MAX_STEPS, devices: int = 1,
                     slots: int | None = None) -> EpisodeStats:
    """E populations, each in its own environment, in one queue per device: keys (E, 2), weights
    (E, P, 2720), legs (E, P, 8), envs [E] -> EpisodeStats (E, P, rollouts). Environment e's
    episodes are ``episodes(keys[e], weights[e], legs[e], envs[e])``'s (the same keys), but all
    E * P * rollouts share the slots (a vmap of E queues would run until the slowest environment's
    last episode ended, stepping the other environments' idle slots meanwhile). The rows are laid out
    individual-major, so each device's share holds every environment. Concrete inputs are
    validated as ``episodes`` validates them, per environment."""
    e, p = weights.shape[:2]
    if not is_traced((weights, legs, envs)):
        for i in range(e):
            check_inputs(weights[i], legs[i], jax.tree.map(lambda x: x[i], envs), rollouts,
                         max_steps)
    check_slots(slots)
    ep_keys = jax.vmap(lambda k: jax.random.split(k, p * rollouts).reshape(p, rollouts, -1))(keys)
    rows = lambda x: jnp.swapaxes(x, 0, 1).reshape((p * e,) + x.shape[2:])  # (P, E) order
    env_rows = jax.tree.map(lambda x: jnp.tile(x, (p,) + (1,) * (x.ndim - 1)), envs)
    run = devices_.split_rows(functools.partial(_episodes, max_steps=max_steps, slots=slots,
                                                env_axis=0), devices, 4)
    st = run(rows(ep_keys), rows(jnp.asarray(weights)), rows(jnp.asarray(legs)), env_rows)
    return jax.tree.map(lambda x: jnp.swapaxes(x.reshape((p, e) + x.shape[1:]), 0, 1), st)


def rollout(key: jax.Array, weights: jax.Array, legs: jax.Array, env_params,
            max_steps: int = env.MAX_STEPS):
    """One episode: weights (2720,), legs (8,) -> (return (), length () int32)."""
    st = episodes(key, weights[None], legs[None], env_params, 1, max_steps)
    return st.ret[0, 0], st.length[0, 0]


def evaluate(key: jax.Array, weights: jax.Array, legs: jax.Array, env_params,
             rollouts: int = ROLLOUTS, max_steps: int = env.MAX_STEPS,
             devices: int = 1, slots: int | None = None) -> jax.Array:
    """Fitness (P,) = mean return over ``rollouts`` episodes; costs P evaluations."""
    return ordered_mean(episodes(key, weights, legs, env_params, rollouts, max_steps, devices,
                                 slots).ret)


def make_eval_fn(rollouts: int = ROLLOUTS, max_steps: int = env.MAX_STEPS, devices: int = 1,
                 slots: int | None = None):
    """An ``EvalFn`` (key, weights (P, 2720), legs (P, 8), env_params) -> fitness (P,) with the
    rollout count, horizon and device split fixed; hashable and stable per arguments so jit caches
    reuse it. ``devices`` > 1: every call's individuals are split over that many devices."""
    if not isinstance(devices, (int, np.integer)) or isinstance(devices, bool) or devices < 1:
        raise ValueError(f"devices = {devices!r} is invalid: must be an int >= 1")
    check_slots(slots)
    return _eval_fn(int(rollouts), int(max_steps), int(devices),
                    None if slots is None else int(slots))


@functools.lru_cache(maxsize=None)
def _eval_fn(rollouts_: int, max_steps: int, devices: int = 1, slots: int | None = None):
    def eval_fn(key, weights, legs, env_params):
        return evaluate(key, weights, legs, env_params, rollouts_, max_steps, devices, slots)

    def with_counts(key, weights, legs, env_params):
        """(fitness (P,), nonfinite (P,) int32, env steps (P,) int32 of each one's episodes)."""
        st = episodes(key, weights, legs, env_params, rollouts_, max_steps, devices, slots)
        return (ordered_mean(st.ret), st.nonfinite.sum(-1, dtype=jnp.int32),
                st.length.sum(-1, dtype=jnp.int32))

    def with_nonfinite(key, weights, legs, env_params):
        """(fitness (P,), nonfinite (P,) int32: episodes whose physics went non-finite)."""
        return with_counts(key, weights, legs, env_params)[:2]

    def in_envs(keys, weights, legs, envs):
        """Fitness (E, P) of E populations (E, P, ...) in their environments [E], environment e
        with ``keys[e]`` as ``eval_fn`` would score it, all in one queue (``episodes_in_envs``)."""
        return ordered_mean(episodes_in_envs(keys, weights, legs, envs, rollouts_, max_steps,
                                             devices, slots).ret)

    eval_fn.__name__ = f"eval_fn_r{rollouts_}_t{max_steps}" + (f"_d{devices}" if devices > 1 else "")
    eval_fn.with_nonfinite = with_nonfinite
    eval_fn.with_counts = with_counts
    eval_fn.in_envs = in_envs
    return eval_fn
