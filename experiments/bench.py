"""`python -m experiments.bench`: throughput, penetration and GA cost of poetjax vs gymnasium's Box2D.

Usage::

    JAX_COMPILATION_CACHE_DIR=.jax_cache python -m experiments.bench --json /tmp/bench.json
    python -m experiments.bench --quick --batches 1,4 --steps 10 --json /tmp/q.json   # seconds

Sections (each in one process, one after the other):

1. **Lockstep env-steps/s** at each batch (default 1, 64, 768, plus 15360 off-CPU): a jitted
   ``lax.scan`` of ``--steps`` env steps over a vmapped ``env.step`` (full terrain polyline, lidar,
   reward) with random controllers (``policy.init`` weights x 0.3) on a mix of terrains (rough, pits,
   stairs, stumps, everything together) and bodies (``morphology.LOW``, ``HIGH``, the default and
   random ones), from their initial states (the first step is each walker's reset step, the same
   physics; no reset program of its own to compile). ``done`` is forced to False before every
   step, so every walker is stepped: this is the cost of lockstep vmap, counted as batch x steps.
   Compile time (``lower().compile()``) and ``LOCKSTEP_REPEATS`` compiled calls (``calls_s``; the
   figure is the fastest, as gymnasium's is the best of ``GYM_REPEATS`` runs) are reported
   separately, with the peak memory (process RSS high-water mark on CPU; the device's
   ``peak_bytes_in_use`` elsewhere: both are process-wide, monotone high-water marks) and XLA's
   own temp-buffer size of the compiled function.
2. **Penetration** from proper episodes (``evaluate.episodes``, 1 rollout, early exit, frozen done
   states) of random controllers, >= 256 walkers over each mix (``MIXES``: the terrain mix above,
   and the obstacle mix of stumps, stairs and pits at mid-range parameters) and the same bodies:
   p95 and worst of the per-episode deepest penetration before any fall of box corners into the
   ground (``max_pen``) and of terrain corners into the leg boxes (``max_vpen``), fraction past
   5 / 20 cm; p95 and worst of the per-episode largest joint-limit overshoot (``max_limit``, rad);
   non-finite episodes (``nonfinite_episodes`` in all: mixes and, below, devices).
3. **gymnasium** ``BipedalWalkerHardcore-v3`` in this same process: the same 24-40-40-4 no-bias
   policy in numpy (weights from ``policy.init`` x 0.3), reset on termination or truncation
   (reset time included). ``ratio_vs_gymnasium_machine`` = poetjax env-steps/s at batch 768 (or
   ``ratio_batch``: the largest batch run when 768 is not among them) / (gym env-steps/s x
   ``os.cpu_count()``), i.e. against gymnasium run as one process per core on this machine.
4. **GA**: seconds per ``ga.make_generation`` call of the paper's 192 x 4 rollouts x 1000 steps
   on flat ground (POET's root environment), timing the second call; ``--quick`` uses a reduced
   generation (pop 16, 4 rollouts, 100 steps), labelled ``"quick (reduced)"``. Episodes end early
   (on a CPU through the evaluation's episode queue, ``evaluate.CPU_SLOTS`` slots per device that
   start the next episode as one ends; elsewhere the lockstep loop stops when all of the batch are
   done), so this is the real cost of a generation of random controllers, not batch x steps.
   ``queue_slots`` in the JSON records the slot count.

5. **A run's generations**: ``python -m experiments.static --preset paper --generations 11`` itself
   (``poetjax.train`` with a run directory in a temporary folder: the runner, its stored programs,
   records and checkpoints), each generation's ``step_seconds`` as its metrics.jsonl records it,
   the wall seconds between generations and their env-steps. The figure is the median over
   generations 2..G (generation 1 traces, compiles or loads the program): what a run pays, where
   section 4's generation of random controllers is a lower bound (a run's population stands
   longer, so its episodes are longer). ``--quick``: the smoke preset, 2 generations.

6. **Devices**: lockstep env-steps/s at ``--devices-batch`` (default 768) with the batch split over
   the devices (``NamedSharding`` on the walker axis, ``poetjax.sharding``): on a CPU, in a
   subprocess with ``--host-devices`` (default 4) forced host devices against the one-device
   figure of section 1 (expected flat on 2 cores; it must not regress); on an accelerator, over
   every local device, with the per-device throughput.

``--quick`` shrinks everything (steps 50, penetration horizon 100, gym 500 steps, reduced GA, the
smoke preset's run); the ``--pen-*``/``--gym-steps``/``--ga-*``/``--run-*`` flags override single
settings. A persistent compilation cache (``JAX_COMPILATION_CACHE_DIR``) makes compile times
cache-load times; the JSON records it. ``compiles`` in the JSON: every XLA program this process
built (``poetjax.compile_log.recording``), per section (``throughput``, ``all_cores``, ``stages``,
``penetration``, ``gym``, ``ga``, ``run``, ``devices``) and in all: how many were compiled and how
many loaded from the cache, the seconds compiling and tracing + lowering, the dearest programs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import poetjax
from poetjax.jsonable import jsonable
from poetjax import compile_cache, compile_log, devices, env, evaluate, ga, morphology, policy
from poetjax import constraints, runfiles, sharding, terrain, walker
from poetjax.run.presets import PRESETS

WEIGHT_SCALE = 0.3  # random controllers: policy.init x 0.3, so not every episode dies at once
DEFAULT_BATCHES = (1, 64, 768, 3072)
ALL_CORE_BATCHES = (64, 768, 3072)  # split over every device (on a CPU: one per core)
ACCEL_BATCH = 15360  # added to the default batches when the backend is not the CPU
RATIO_BATCH = 768
GYM_REPEATS = 3  # gymnasium runs of --gym-steps each; the best is its figure
LOCKSTEP_REPEATS = GYM_REPEATS  # compiled lockstep calls per figure, the best taken: same as gym
PAST_5CM, PAST_20CM = 0.05, 0.20


def terrain_mix() -> list[tuple[str, terrain.EnvParams]]:
    """The benchmark's terrains (docs/spec.md §3 units: TS), hardest-first is not implied."""
    return [
        ("rough", terrain.make(roughness=6.0)),
        ("pits", terrain.make(roughness=1.0, pit_gap=(1.5, 4.0))),
        ("stairs", terrain.make(stair_height=(0.5, 1.5), stair_steps=5)),
        ("stumps", terrain.make(stump_height=(0.5, 2.0))),
        ("all", terrain.make(roughness=3.0, pit_gap=(1.0, 3.0), stump_height=(0.5, 1.5),
                             stair_height=(0.4, 1.0), stair_steps=4)),
    ]


def obstacle_mix() -> list[tuple[str, terrain.EnvParams]]:
    """The obstacle mix: stumps, stairs and pits at mid-range parameters (about half their mutation
    bounds' reach above the first appearance, as POET's mutations grow them), where terrain corners
    meet the legs' sides. Five terrains, as ``terrain_mix``: both mixes share one compiled program."""
    return [
        ("stumps_mid", terrain.make(stump_height=(1.0, 2.5))),
        ("stairs_mid", terrain.make(stair_height=(1.0, 2.0), stair_steps=5)),
        ("pits_mid", terrain.make(pit_gap=(2.0, 5.0))),
        ("pits_stumps_mid", terrain.make(pit_gap=(1.5, 3.5), stump_height=(1.0, 2.0))),
        ("obstacles_mid", terrain.make(roughness=1.0, pit_gap=(1.5, 4.0), stump_height=(1.0, 2.0),
                                       stair_height=(0.8, 1.6), stair_steps=4)),
    ]


MIXES = {"flat_mix": terrain_mix, "obstacle_mix": obstacle_mix}  # penetration sections


BODY_KINDS = ("low", "high", "default", "random")


def bodies(key: jax.Array, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Legs (n, 8) cycling smallest (LOW), largest (HIGH), default, random; and the kind index (n,)."""
    legs = np.array(morphology.sample(key, n), np.float32)
    kind = np.arange(n) % len(BODY_KINDS)
    legs[kind == 0] = morphology.LOW
    legs[kind == 1] = morphology.HIGH
    legs[kind == 2] = morphology.DEFAULT_LEGS
    return legs, kind


def level_batch(key: jax.Array, n: int):
    """n walkers: terrain i % 5 (5 is coprime to the 4 body kinds, so every pair occurs for n >= 20),
    body i % 4. Returns (legs (n, 8), batched EnvParams (n,), terrain index (n,), body kind (n,))."""
    mix = terrain_mix()
    t_idx = np.arange(n) % len(mix)
    params = terrain.stack([mix[i][1] for i in t_idx])
    legs, kind = bodies(key, n)
    return jnp.asarray(legs), params, t_idx, kind


def random_weights(key: jax.Array, n: int) -> jax.Array:
    return policy.init(key, n) * WEIGHT_SCALE


# --------------------------------------------------------------------------------------------------
# Measurement helpers
# --------------------------------------------------------------------------------------------------


def _block(tree):
    return jax.tree.map(lambda x: x.block_until_ready() if hasattr(x, "block_until_ready") else x,
                        tree)


def peak_mem_mb() -> float:
    """Process-wide high-water mark in MiB: device peak_bytes_in_use off-CPU when available, else
    the process RSS peak (ru_maxrss, KiB on Linux)."""
    if jax.default_backend() != "cpu":
        try:
            stats = jax.local_devices()[0].memory_stats() or {}
            if "peak_bytes_in_use" in stats:
                return stats["peak_bytes_in_use"] / 2**20
        except Exception:  # noqa: BLE001 - not every backend implements memory_stats
            pass
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 if sys.platform != "darwin" else rss / 2**20


def _temp_mb(compiled) -> float | None:
    try:
        ma = compiled.memory_analysis()
        return None if ma is None else float(ma.temp_size_in_bytes) / 2**20
    except Exception:  # noqa: BLE001
        return None


def _aot(fn, *args):
    """(compiled, seconds to trace + lower, seconds to compile) of a jitted fn at these args."""
    fn = fn if hasattr(fn, "lower") else jax.jit(fn)
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    return compiled, t1 - t0, time.perf_counter() - t1


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = _block(fn(*args))
    return out, time.perf_counter() - t0


# --------------------------------------------------------------------------------------------------
# 1. Lockstep throughput
# --------------------------------------------------------------------------------------------------


def _lockstep(states: env.WalkerState, weights: jax.Array, steps: int):
    """``steps`` env steps of every walker, done forced False; returns (final states, ever-fell (B,),
    ever-nonfinite (B,))."""
    act = jax.vmap(policy.apply)
    stp = jax.vmap(env.step)

    mats = jax.vmap(policy.unflatten)(weights)  # split once, as evaluate's loops do

    def body(carry, _):
        s, fell = carry
        s = s.replace(done=jnp.zeros_like(s.done))
        s = stp(s, act(mats, s.obs))
        return (s, fell | s.fell), None

    (s, fell), _ = jax.lax.scan(body, (states, jnp.zeros_like(states.fell)), None, length=steps)
    return s, fell, s.nonfinite


def lockstep_levels(key: jax.Array, batch: int):
    """Initial states (batch,) of the level mix, before their reset step, and random controllers
    (batch, 2720). A lockstep's first step is each walker's reset step (``env.step`` on a state
    from ``env.init``; it steps the same physics), so no separate reset program is compiled.
    Walkers are independent, so a prefix of a bigger batch is a smaller one: slice per batch."""
    k_lvl, k_w, k_init = jax.random.split(key, 3)
    legs, params, _, _ = level_batch(k_lvl, batch)
    init = jax.jit(jax.vmap(env.init))
    return _block(init(jax.random.split(k_init, batch), legs, params)), random_weights(k_w, batch)


def bench_throughput(states: env.WalkerState, weights: jax.Array, steps: int,
                     keep: dict | None = None) -> dict:
    """Lockstep env-steps/s of ``steps`` steps of the batch ``states`` (B,) with weights (B, 2720).
    ``keep``: receives "rate", a callable that runs the compiled program once more and returns
    its env-steps/s (the paired rounds with gymnasium, ``bench_gym``'s ``between``)."""
    batch = weights.shape[0]
    run = lambda s, w: _lockstep(s, w, steps)
    compiled, trace_s, xla_s = _aot(run, states, weights)
    calls_s = []
    for _ in range(LOCKSTEP_REPEATS):  # all compiled runs of the same work: the fastest is the
        (final, fell, nonfinite), t = _timed(compiled, states, weights)  # least disturbed, as gym's
        calls_s.append(t)
    first_s, second_s = calls_s[0], (calls_s[1] if len(calls_s) > 1 else None)
    run_s = min(calls_s)
    n = batch * steps
    if keep is not None:
        keep["rate"] = lambda: n / _timed(compiled, states, weights)[1]
    return {
        "batch": batch, "steps": steps, "env_steps": n, "compile_s": trace_s + xla_s,
        "trace_s": trace_s, "xla_compile_s": xla_s,
        "first_call_s": first_s, "second_call_s": second_s, "calls_s": calls_s, "run_s": run_s,
        "env_steps_per_s": n / run_s, "peak_mem_mb": peak_mem_mb(), "xla_temp_mb": _temp_mb(compiled),
        "frac_fell": float(np.mean(np.asarray(fell))),
        "frac_nonfinite": float(np.mean(np.asarray(nonfinite))),
        "all_obs_finite": bool(np.all(np.isfinite(np.asarray(final.obs)))),
    }


# --------------------------------------------------------------------------------------------------
# 2. Penetration from proper episodes
# --------------------------------------------------------------------------------------------------


def bench_penetration(key: jax.Array, min_batch: int, horizon: int, mix=terrain_mix) -> dict:
    """Random-controller episodes (1 rollout each) on every terrain of ``mix()``, >= min_batch in
    all: box corners into the ground (``*_penetration_m``, ``max_pen``) and terrain corners into
    the leg boxes (``*_vertex_penetration_m``, ``max_vpen``), both past the contact skin."""
    mix = mix()
    g = len(mix)
    per = max(len(BODY_KINDS), math.ceil(min_batch / g))
    k_lvl, k_w, k_ep = jax.random.split(key, 3)
    legs, kind = bodies(k_lvl, per)  # the same bodies on every terrain
    legs = jnp.broadcast_to(jnp.asarray(legs), (g, per, 8))
    weights = random_weights(k_w, g * per).reshape(g, per, -1)
    params = terrain.stack([p for _, p in mix])
    keys = jax.random.split(k_ep, g)

    def run(keys, weights, legs, params):
        ep = lambda k, w, l, p: evaluate.episodes(k, w, l, p, 1, horizon)
        return jax.vmap(ep)(keys, weights, legs, params)

    compiled, trace_s, xla_s = _aot(run, keys, weights, legs, params)
    stats, run_s = _timed(compiled, keys, weights, legs, params)
    pen = np.asarray(stats.max_pen)[..., 0]  # (g, per)
    vpen = np.asarray(stats.max_vpen)[..., 0]
    lim = np.asarray(stats.max_limit)[..., 0]
    length = np.asarray(stats.length)[..., 0]
    flat_pen, flat_vpen = pen.reshape(-1), vpen.reshape(-1)
    return {
        "episodes": int(flat_pen.size), "horizon": horizon, "rollouts": 1,
        "terrains": [name for name, _ in mix], "body_kinds": list(BODY_KINDS),
        "compile_s": trace_s + xla_s, "trace_s": trace_s, "xla_compile_s": xla_s, "run_s": run_s,
        "env_steps": int(length.sum()), "env_steps_per_s": float(length.sum()) / run_s,
        "mean_length": float(length.mean()),
        "frac_fell": float(np.asarray(stats.fell).mean()),
        "frac_nonfinite": float(np.asarray(stats.nonfinite).mean()),
        "nonfinite_episodes": int(np.asarray(stats.nonfinite).sum()),
        "p95_penetration_m": float(np.percentile(flat_pen, 95)),
        "worst_penetration_m": float(flat_pen.max()),
        "median_penetration_m": float(np.median(flat_pen)),
        "p95_vertex_penetration_m": float(np.percentile(flat_vpen, 95)),
        "worst_vertex_penetration_m": float(flat_vpen.max()),
        "frac_past_5cm": float(np.mean(np.maximum(flat_pen, flat_vpen) > PAST_5CM)),
        "frac_past_20cm": float(np.mean(np.maximum(flat_pen, flat_vpen) > PAST_20CM)),
        "worst_by_terrain_m": {name: float(pen[i].max()) for i, (name, _) in enumerate(mix)},
        "worst_vertex_by_terrain_m": {name: float(vpen[i].max())
                                      for i, (name, _) in enumerate(mix)},
        "worst_by_body_m": {b: float(pen[:, kind == j].max()) for j, b in enumerate(BODY_KINDS)},
        "p95_limit_overshoot_rad": float(np.percentile(lim, 95)),
        "worst_limit_overshoot_rad": float(lim.max()),
        "worst_limit_overshoot_by_body_rad": {b: float(lim[:, kind == j].max())
                                              for j, b in enumerate(BODY_KINDS)},
        "frac_past_5cm_by_body": {b: float(np.mean(pen[:, kind == j] > PAST_5CM))
                                  for j, b in enumerate(BODY_KINDS)},
    }


# --------------------------------------------------------------------------------------------------
# 3. gymnasium Box2D
# --------------------------------------------------------------------------------------------------


def make_gym_env():
    import gymnasium

    try:
        return gymnasium.make("BipedalWalkerHardcore-v3", disable_env_checker=True), \
            "BipedalWalkerHardcore-v3"
    except gymnasium.error.Error:
        return gymnasium.make("BipedalWalker-v3", hardcore=True, disable_env_checker=True), \
            "BipedalWalker-v3(hardcore=True)"


def numpy_policy(weights: jax.Array):
    """The 24-40-40-4 no-bias policy as numpy float32 matrices."""
    return [np.asarray(m, np.float32) for m in policy.unflatten(weights)]


def bench_gym(key: jax.Array, steps: int, seed: int = 0, repeats: int = GYM_REPEATS,
              between=None) -> dict:
    """gymnasium's walker, one process: ``repeats`` runs of ``steps`` steps (random controllers,
    resets included); the best run's env-steps/s is the figure (the least disturbed on a shared
    machine, as each lockstep figure is the best of ``LOCKSTEP_REPEATS`` calls). ``between``: a
    callable run before each gymnasium run and returning poetjax's env-steps/s, so that the two
    are measured in alternating, paired rounds ("paired_env_steps_per_s"): this machine's speed
    moves by tens of percent within minutes, and figures taken minutes apart do not compare."""
    import gymnasium

    gym_env, env_id = make_gym_env()
    controllers = [numpy_policy(w) for w in random_weights(key, 8)]
    episodes, reset_s, ctrl, rates, paired = 0, 0.0, 0, [], []
    for rep in range(repeats):
        if between is not None:
            paired.append(float(between()))
        obs, _ = gym_env.reset(seed=seed + rep)
        w1, w2, w3 = controllers[ctrl]
        t0 = time.perf_counter()
        for _ in range(steps):
            a = ((np.asarray(obs, np.float32) @ w1) @ w2) @ w3
            obs, _, terminated, truncated, _ = gym_env.step(a)
            if terminated or truncated:
                episodes += 1
                ctrl = (ctrl + 1) % len(controllers)
                w1, w2, w3 = controllers[ctrl]
                r0 = time.perf_counter()
                obs, _ = gym_env.reset()
                reset_s += time.perf_counter() - r0
        rates.append(steps / (time.perf_counter() - t0))
    gym_env.close()
    best = max(rates)
    return {
        "env_id": env_id, "gymnasium_version": gymnasium.__version__, "steps": steps,
        "repeats": repeats, "seconds": steps / best, "env_steps_per_s": best,
        "repeat_env_steps_per_s": rates, "episodes_ended": episodes,
        "mean_reset_ms": 1000.0 * reset_s / episodes if episodes else None,
        "resets_included": True, "paired_env_steps_per_s": paired or None,
    }


# --------------------------------------------------------------------------------------------------
# 4. GA generation
# --------------------------------------------------------------------------------------------------


def ga_label(pop_size: int, rollouts: int, max_steps: int, quick: bool = False) -> str:
    """The GA section's label: "full" at the paper's 192 x 4 x 1000, else reduced."""
    if (pop_size, rollouts, max_steps) == (192, 4, 1000):
        return "full"
    return "quick (reduced)" if quick else "custom (reduced)"


def bench_ga(key: jax.Array, pop_size: int, rollouts: int, max_steps: int, label: str,
             n_devices: int = 1) -> dict:
    cfg = ga.GAConfig(pop_size=pop_size, rollouts=rollouts)
    gen = ga.make_generation(cfg, evaluate.make_eval_fn(rollouts, max_steps, n_devices))
    k_init, k1, k2 = jax.random.split(key, 3)
    pop = ga.init(k_init, cfg)
    params = terrain.flat()
    compiled, trace_s, xla_s = _aot(gen, k1, pop, params)
    (pop1, _), first_s = _timed(compiled, k1, pop, params)
    # the AOT program takes exactly the input layout it was compiled for; on several devices the
    # output population's layout (XLA's choice) differs from it, so it is laid out as required
    # (the runner's stored programs fix theirs: replicated in and out)
    pop1 = jax.device_put(pop1, compiled.input_shardings[0][1])
    (_, st), run_s = _timed(compiled, k2, pop1, params)
    return {
        "label": label, "pop_size": pop_size, "rollouts": rollouts, "max_steps": max_steps,
        "terrain": "flat", "evaluations_per_generation": int(st.evaluations),
        "max_env_steps_per_generation": 2 * pop_size * rollouts * max_steps,
        "compile_s": trace_s + xla_s, "trace_s": trace_s, "xla_compile_s": xla_s,
        "first_call_s": first_s, "seconds_per_generation": run_s,
        # what the generation stepped: a run's later generations, whose populations stand and walk,
        # step more (a generation's cost follows its summed episode lengths, up to the maximum)
        "env_steps": int(st.env_steps), "env_steps_per_s": int(st.env_steps) / run_s,
        "best_fitness": float(st.best_fitness), "devices": n_devices,
        # per eval call and device: split_rows pads the P individuals to a multiple of the devices
        "queue_slots": evaluate.queue_slots(-(-pop_size // n_devices) * rollouts),
    }


def bench_stages(states: env.WalkerState, weights: jax.Array, reps: int = 10) -> dict:
    """Microseconds per batch of each stage of an env step (one device): every stage is jitted
    alone over the batch (nested stages include what they build on; ``substep`` is one 10 ms
    physics step with the welded warm start and the PGS; an env step is ``SUBSTEPS`` of them plus
    the rest)."""
    from brax.generalized import dynamics, mass
    from brax.generalized.constraint import point_jacobian

    from poetjax import contacts, solver

    b = int(states.t.shape[0])
    act = jax.vmap(policy.apply)(weights, states.obs)
    target = jnp.asarray(walker.MOTOR_SPEED) * jnp.sign(act)
    cap = walker.MOTOR_TORQUE * jnp.clip(jnp.abs(act), 0.0, 1.0)

    def kin(s):
        sys = walker.body_system(s.legs)
        return walker._kin(sys, s.phys.q, s.phys.qd)

    def massm(s):
        sys = walker.body_system(s.legs)
        return mass.matrix(sys, walker._kin(sys, s.phys.q, s.phys.qd)[1])

    def inverse(s):
        return solver.spd_inverse(massm(s))

    def bias(s):
        sys = walker.body_system(s.legs)
        _, st = walker._kin(sys, s.phys.q, s.phys.qd)
        mm = mass.matrix(sys, st)
        st = st.replace(mass_mx=mm, mass_mx_inv=solver.spd_inverse(mm))
        return dynamics.forward(sys, st, jnp.zeros(walker.NQ))

    def geometry(s):
        sys = walker.body_system(s.legs)
        x, st = walker._kin(sys, s.phys.q, s.phys.qd)
        d, n, p = walker.candidates(s.tx, s.ty, s.legs, x)
        sel = jax.lax.top_k(-d, walker.NUM_SLOTS)[1]
        jac = jax.vmap(point_jacobian, in_axes=(None, None, None, 0, 0))(
            sys, st.root_com, st.cdof, jax.vmap(walker._to3)(p[sel]),
            jnp.asarray(walker.CAND_LINK)[sel])
        return d, jac.vel

    def substep(s, t, c):
        return walker.substep(walker.body_system(s.legs), s.legs, s.tx, s.ty, s.phys, t, c, 0.0)

    stages = {
        "env_step": (lambda s, a: env.step(s, a), (states, act)),
        "kinematics_com": (kin, (states,)),
        "mass_matrix": (massm, (states,)),
        "mass_matrix_inverse": (inverse, (states,)),
        "bias_forces": (bias, (states,)),
        "contacts_jacobians": (geometry, (states,)),
        "substep": (substep, (states, target, cap)),
        "lidar": (lambda s: contacts.raycast(s.tx, s.ty, s.phys.q[:2], jnp.asarray(env.LIDAR_DIRS),
                                             env.LIDAR_RANGE), (states,)),
        "hull_overlap": (lambda s: contacts.polygon_hits_ground(
            s.tx, s.ty, walker.hull_polygon(s.phys.q), margin=walker.CONTACT_SKIN), (states,)),
        "policy": (lambda w, s: policy.apply(w, s.obs), (weights, states)),
    }
    out = {}
    for name, (fn, args) in stages.items():
        f = jax.jit(jax.vmap(fn))
        _block(f(*args))
        t0 = time.perf_counter()
        for _ in range(reps):
            r = f(*args)
        _block(r)
        out[name] = (time.perf_counter() - t0) / reps * 1e6
    # one PGS solve as the step runs it (impulse form, 24 rows, SOLVER_SWEEPS) on random rows
    n, nq = constraints.NUM_ROWS, constraints.NQ
    ka, kb, kc = jax.random.split(jax.random.PRNGKey(0), 3)
    rows = jax.random.normal(ka, (b, n, nq)).at[:, constraints.MOTOR_ROWS].set(
        jnp.eye(nq)[constraints.HINGE_DOFS])
    rows = rows.at[:, constraints.LIMIT_ROWS].set(jnp.eye(nq)[constraints.HINGE_DOFS])
    m = jax.random.normal(kb, (b, nq, nq))
    minv = jnp.linalg.inv(jnp.einsum("bij,bkj->bik", m, m) + jnp.eye(nq))
    rhs = jax.random.normal(kc, (b, n))
    lo = jnp.zeros((b, n)).at[:, constraints.MOTOR_ROWS].set(-80.0)
    hi = jnp.full((b, n), jnp.inf).at[:, constraints.MOTOR_ROWS].set(80.0)
    pgs = jax.jit(jax.vmap(lambda rows, minv, rhs, lo, hi: solver.pgs_impulse(
        rows, minv @ rows.T, rhs, lo, hi, jnp.zeros(n), jnp.ones(n, bool), constraints.SOLVER_SWEEPS,
        constraints.ROW_ORDER, constraints.PAIRS, jnp.ones(4), None, constraints.UNIT_ROWS)))
    _block(pgs(rows, minv, rhs, lo, hi))
    t0 = time.perf_counter()
    for _ in range(reps):
        x = pgs(rows, minv, rhs, lo, hi)
    _block(x)
    out["pgs_sweeps"] = (time.perf_counter() - t0) / reps * 1e6
    return {"batch": b, "us_per_batch": out,
            "note": "each stage jitted alone; nested stages include what they build on"}


# --------------------------------------------------------------------------------------------------
# 5. A run's generations
# --------------------------------------------------------------------------------------------------


def bench_run(preset: str, generations: int, seed: int = 0) -> dict:
    """The first ``generations`` of a Static run at ``preset`` by the runner itself (``poetjax.train``
    into a temporary run directory, as ``python -m experiments.static`` runs it): per generation its
    recorded ``step_seconds``, the wall seconds since the previous one (records and checkpoints
    included; the first since the call) and env-steps; the median and maximum over 2..G."""
    marks = [time.perf_counter()]
    with tempfile.TemporaryDirectory(prefix="poetjax-bench-run-") as tmp:
        trained = poetjax.train("static", preset=preset, seed=seed, out=Path(tmp) / "run",
                                overrides={"generations": generations},
                                progress_fn=lambda gen, rec: marks.append(time.perf_counter()))
        _, recs = trained
        saved = trained.config  # its config.json
    step = [float(r["step_seconds"]) for r in recs]
    steps = [int(r["env_steps"]) for r in recs]
    later = step[1:] or step
    return {
        "method": "static", "preset": preset, "seed": seed, "generations": len(recs),
        "pop_size": int(saved["config"]["ga"]["pop_size"]),
        "rollouts": int(saved["config"]["ga"]["rollouts"]),
        "max_steps": int(saved["run"]["max_steps"]), "devices": int(saved["options"]["devices"]),
        "step_seconds": step, "wall_seconds": [b - a for a, b in zip(marks, marks[1:])],
        "env_steps": steps, "best_fitness": [float(r["best_fitness"]) for r in recs],
        "first_generation_s": step[0],
        # generations 2..G: generation 1 also traces, compiles or loads its program
        "median_step_seconds": float(np.median(later)), "max_step_seconds": max(later),
        "env_steps_per_s": sum(steps[1:] or steps) / sum(later),
    }


# --------------------------------------------------------------------------------------------------
# 6. Devices
# --------------------------------------------------------------------------------------------------


def bench_sharded(key: jax.Array, batch: int, steps: int, keep: dict | None = None) -> dict:
    """Lockstep throughput with the batch (B,) split over every local device (B divisible by it)."""
    devices = jax.local_devices()
    n = len(devices)
    if batch % n:
        raise SystemExit(f"--devices-batch = {batch} is invalid: must be a multiple of the "
                         f"{n} devices")
    states, weights = sharding.shard_population(lockstep_levels(key, batch),
                                                sharding.make_mesh(devices))
    r = bench_throughput(states, weights, steps, keep)
    r["devices"] = n
    r["env_steps_per_s_per_device"] = r["env_steps_per_s"] / n
    return r


def bench_host_devices(n: int, batch: int, steps: int, seed: int) -> dict:
    """``bench_sharded`` in a subprocess with ``n`` forced host (CPU) devices; its result dict."""
    import subprocess

    env_vars = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") +
                                           f" --xla_force_host_platform_device_count={n}").strip(),
                    JAX_PLATFORMS="cpu")
    if jax.config.jax_compilation_cache_dir:
        env_vars["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
    cmd = [sys.executable, "-m", "experiments.bench", "--sharded-only", "--devices-batch",
           str(batch), "--steps", str(steps), "--seed", str(seed)]
    res = subprocess.run(cmd, env=env_vars, capture_output=True, text=True, timeout=3600,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if res.returncode != 0:
        raise RuntimeError(f"the {n}-device benchmark failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _per_devices(batch: int, n: int) -> int:
    """``batch`` rounded down to a multiple of ``n`` devices (at least ``n``)."""
    return batch - batch % n or n


# --------------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------------


def _device_info() -> dict:
    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": d.device_kind, "backend": jax.default_backend(),
            "num_devices": jax.device_count(), "jax_version": jax.__version__,
            "python": platform.python_version(), "cpu_model": runfiles.cpu_model(),
            "vector_isa": runfiles.vector_isa()}


def _parse_batches(text: str) -> list[int]:
    try:
        out = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--batches: expected comma-separated ints, got {text!r}")
    if not out or any(b < 1 for b in out):
        raise argparse.ArgumentTypeError(f"--batches: batch sizes must be >= 1, got {text!r}")
    return list(dict.fromkeys(out))  # in order, without repeats


def _positive(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an int >= 1, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__.split("\n")[0])
    p.add_argument("--json", metavar="PATH", help="write the results as JSON here")
    p.add_argument("--quick", action="store_true", help="small settings (and a reduced GA)")
    p.add_argument("--batches", type=_parse_batches, default=None,
                   help="comma-separated lockstep batch sizes (default 1,64,768 [+15360 off-CPU])")
    p.add_argument("--steps", type=_positive, default=None,
                   help="env steps per lockstep run (default 200; --quick 50)")
    p.add_argument("--skip-gym", action="store_true", help="skip the gymnasium comparison")
    p.add_argument("--skip-ga", action="store_true", help="skip the GA generation")
    p.add_argument("--pen-batch", type=_positive, default=256,
                   help="minimum number of penetration episodes (default 256)")
    p.add_argument("--pen-steps", type=_positive, default=None,
                   help="penetration episode horizon (default 300; --quick 100)")
    p.add_argument("--gym-steps", type=_positive, default=None,
                   help="gymnasium env steps (default 3000; --quick 500)")
    p.add_argument("--ga-pop", type=_positive, default=None, help="GA pop size (even; 192 / quick 16)")
    p.add_argument("--ga-rollouts", type=_positive, default=None, help="GA rollouts (default 4)")
    p.add_argument("--ga-steps", type=_positive, default=None, help="GA horizon (1000 / quick 100)")
    p.add_argument("--skip-run", action="store_true", help="skip the run's generations (section 5)")
    p.add_argument("--run-preset", default=None, choices=PRESETS,
                   help="preset of the Static run whose generations are timed (paper / quick: smoke)")
    p.add_argument("--run-generations", type=_positive, default=None,
                   help="generations of that run (default 11; --quick 2)")
    p.add_argument("--devices-batch", type=_positive, default=None,
                   help="batch of the device section (default 768; --quick: the largest batch)")
    p.add_argument("--devices", type=_positive, default=None,
                   help="host devices on a CPU (default one per core): the all-core section")
    p.add_argument("--host-devices", type=int, default=4,
                   help="forced host devices of the CPU device section (default 4; 0 skips it)")
    p.add_argument("--sharded-only", action="store_true",
                   help="only the all-device throughput at --devices-batch, as one JSON line (the "
                        "forced-host-devices measurement runs the bench so in a subprocess)")
    p.add_argument("--seed", type=int, default=0)
    return p


def run(args: argparse.Namespace, mark=lambda section: None) -> dict:
    """Every section the arguments ask for; ``mark(name)`` is called as each section starts
    (``main`` splits its compile records by them)."""
    backend = jax.default_backend()
    batches = args.batches
    if batches is None:
        batches = list(DEFAULT_BATCHES) + ([ACCEL_BATCH] if backend != "cpu" else [])
    steps = args.steps or (50 if args.quick else 200)
    pen_steps = args.pen_steps or (100 if args.quick else 300)
    gym_steps = args.gym_steps or (500 if args.quick else 3000)
    ga_pop = args.ga_pop or (16 if args.quick else 192)
    ga_rollouts = args.ga_rollouts or 4
    ga_steps = args.ga_steps or (100 if args.quick else 1000)
    key = jax.random.PRNGKey(args.seed)
    k_tp, k_pen, k_gym, k_ga = jax.random.split(key, 4)

    res: dict = {
        "device": _device_info(), "cores": os.cpu_count(), "quick": bool(args.quick),
        "loadavg_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "compilation_cache_dir": jax.config.jax_compilation_cache_dir or None,
        "dt": walker.DT, "substeps": walker.SUBSTEPS, "sweeps": constraints.SOLVER_SWEEPS,
        "lock_passes": constraints.LOCK_PASSES,
        "weight_scale": WEIGHT_SCALE, "terrains": [name for name, _ in terrain_mix()],
        "body_kinds": list(BODY_KINDS), "steps": steps, "batches": batches,
    }
    res["throughput"] = {}
    ratio_batch = RATIO_BATCH if RATIO_BATCH in batches else max(batches)
    ratio_prog: dict = {}  # the ratio batch's compiled program, for the rounds paired with gym
    mark("throughput")
    all_states, all_weights = lockstep_levels(k_tp, max(batches))
    for b in batches:
        states, weights = jax.tree.map(lambda x: x[:b], (all_states, all_weights))
        r = bench_throughput(states, weights, steps, ratio_prog if b == ratio_batch else None)
        res["throughput"][str(b)] = r
        print(f"[bench] batch {b:>6}: {r['env_steps_per_s']:10.0f} env-steps/s "
              f"(compile {r['compile_s']:.1f} s)", flush=True)
    tp = res["throughput"]
    res["env_steps_per_s"] = {k: v["env_steps_per_s"] for k, v in tp.items()}
    n_dev = jax.local_device_count()
    res["all_cores"] = {"devices": n_dev, "throughput": {}}
    if n_dev > 1 and not args.quick:
        mark("all_cores")
        for b in ALL_CORE_BATCHES:
            r = bench_sharded(k_tp, _per_devices(b, n_dev), steps,
                              ratio_prog if b == ratio_batch else None)
            res["all_cores"]["throughput"][str(b)] = r
            print(f"[bench] batch {b:>6} on {n_dev} devices: {r['env_steps_per_s']:10.0f} "
                  f"env-steps/s", flush=True)
    res["env_steps_per_s_all_cores"] = {k: v["env_steps_per_s"]
                                        for k, v in res["all_cores"]["throughput"].items()}
    if str(RATIO_BATCH) in tp and not args.quick:
        mark("stages")
        st = jax.tree.map(lambda x: x[:RATIO_BATCH], all_states)
        res["stages"] = bench_stages(st, all_weights[:RATIO_BATCH])
        print("[bench] stages (us per batch of 768): " + ", ".join(
            f"{k} {v:.0f}" for k, v in res["stages"]["us_per_batch"].items()), flush=True)
    res["compile_s"] = {k: v["compile_s"] for k, v in tp.items()}
    res["peak_mem_mb"] = {k: v["peak_mem_mb"] for k, v in tp.items()}

    mark("penetration")
    for name, mix in MIXES.items():  # "penetration": the flat mix, as before
        pen = bench_penetration(jax.random.fold_in(k_pen, len(res.get("mixes", {}))),
                                args.pen_batch, pen_steps, mix)
        res.setdefault("mixes", {})[name] = pen
        print(f"[bench] {name} penetration: corners p95 {pen['p95_penetration_m']:.3f} m, worst "
              f"{pen['worst_penetration_m']:.3f} m; terrain corners p95 "
              f"{pen['p95_vertex_penetration_m']:.3f} m, worst "
              f"{pen['worst_vertex_penetration_m']:.3f} m over {pen['episodes']} episodes; "
              f"joint-limit overshoot p95 {pen['p95_limit_overshoot_rad']:.3f} rad, worst "
              f"{pen['worst_limit_overshoot_rad']:.3f} rad; non-finite "
              f"{pen['nonfinite_episodes']}", flush=True)
    res["penetration"] = pen = res["mixes"]["flat_mix"]
    for k in ("p95_penetration_m", "worst_penetration_m", "frac_past_5cm", "frac_past_20cm",
              "p95_limit_overshoot_rad", "worst_limit_overshoot_rad"):
        res[k] = pen[k]
    res["nonfinite_episodes"] = sum(m["nonfinite_episodes"] for m in res["mixes"].values())

    res["ratio_batch"] = ratio_batch
    if args.skip_gym:
        res["gym"] = None
        res["gym_env_steps_per_s"] = None
        res["ratio_vs_gymnasium_machine"] = None
    else:
        # poetjax's ratio-batch program (all cores where run) and gymnasium in alternating rounds
        mark("gym")
        g = bench_gym(k_gym, gym_steps, args.seed, between=ratio_prog.get("rate"))
        res["gym"] = g
        res["gym_env_steps_per_s"] = g["env_steps_per_s"]
        machine = g["env_steps_per_s"] * res["cores"]
        paired = g["paired_env_steps_per_s"]  # the ratio batch is always run: every round paired
        best = max(paired)  # the best of each side's paired rounds
        res["ratio_per_round"] = [p / (q * res["cores"]) for p, q in
                                  zip(paired, g["repeat_env_steps_per_s"])]
        res["ratio_env_steps_per_s"] = best
        res["ratio_vs_gymnasium_machine"] = best / machine
        res["ratio_vs_gymnasium_machine_one_device"] = (
            res["env_steps_per_s"][str(ratio_batch)] / machine)
        print(f"[bench] gymnasium: {g['env_steps_per_s']:.0f} env-steps/s (one process)", flush=True)

    if args.skip_ga:
        res["ga"] = None
        res["ga_seconds_per_generation"] = None
        res["ga_settings"] = None
    else:
        mark("ga")
        label = ga_label(ga_pop, ga_rollouts, ga_steps, args.quick)
        gr = bench_ga(k_ga, ga_pop, ga_rollouts, ga_steps, label, jax.device_count())
        res["ga"] = gr
        res["ga_seconds_per_generation"] = gr["seconds_per_generation"]
        res["ga_settings"] = {k: gr[k] for k in ("label", "pop_size", "rollouts", "max_steps",
                                                 "terrain")}
        print(f"[bench] GA ({label}): {gr['seconds_per_generation']:.2f} s/generation", flush=True)
    res["run"] = None
    if not args.skip_run:
        mark("run")
        preset = args.run_preset or ("smoke" if args.quick else "paper")
        rr = bench_run(preset, args.run_generations or (2 if args.quick else 11), args.seed)
        res["run"] = rr
        print(f"[bench] Static run ({preset}): median {rr['median_step_seconds']:.2f} s per "
              f"generation over 2-{rr['generations']}", flush=True)
    mark("devices")
    res["devices"] = bench_devices(args, k_tp, batches, steps, res)
    res["final_peak_mem_mb"] = peak_mem_mb()
    res["loadavg_at_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return res


def bench_devices(args, key, batches, steps, res) -> dict | None:
    """Section 6: {"batch", "backend", "by_devices": {n: env-steps/s}, "per_device": {n: ...}}."""
    batch = args.devices_batch or (max(batches) if args.quick else RATIO_BATCH)
    backend = jax.default_backend()
    by, per = {}, {}
    if backend == "cpu":
        if args.host_devices <= 0:
            return None
        if str(batch) in res["throughput"] and res["throughput"][str(batch)]["steps"] == steps:
            one = res["throughput"][str(batch)]
        else:
            one = bench_throughput(*lockstep_levels(key, batch), steps)
        by["1"], per["1"] = one["env_steps_per_s"], one["env_steps_per_s"]
        r = bench_host_devices(args.host_devices, _per_devices(batch, args.host_devices), steps,
                               args.seed)
    else:
        r = bench_sharded(key, _per_devices(batch, jax.local_device_count()), steps)
    by[str(r["devices"])], per[str(r["devices"])] = r["env_steps_per_s"], \
        r["env_steps_per_s_per_device"]
    out = {"batch": batch, "backend": backend, "host_devices_forced": backend == "cpu",
           "by_devices": by, "per_device": per, "sharded": r}
    if "1" in by:
        out["ratio_sharded_vs_1"] = r["env_steps_per_s"] / by["1"]
    print("[bench] devices: " + ", ".join(f"{n} -> {v:.0f} env-steps/s" for n, v in by.items())
          + f" at batch {batch}", flush=True)
    return out


SECTION_TOP = 5  # programs listed per section in ``compiles``, dearest first


def compile_sections(records: list[dict], marks: list[tuple[str, int]]) -> dict:
    """``compiles`` of the JSON: this process's XLA builds (``compile_log.recording``) split at
    ``marks`` ((section, records before it); any before the first mark are ``setup``), per
    section and in all (``compile_log.totals``): builds, compiles, cache hits (loads), seconds
    compiling and tracing + lowering, and per section its ``SECTION_TOP`` dearest programs
    (``compile_log.summarise``)."""
    if not marks or marks[0][1] > 0:  # builds before the first section: their own row
        marks = [("setup", 0)] + list(marks)
    sections = {}
    ends = [i for _, i in marks[1:]] + [len(records)]
    for (name, start), end in zip(marks, ends):
        per = compile_log.summarise(records[start:end])
        t = compile_log.totals(per, 3)
        t["programs"] = [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}
                         for r in per[:SECTION_TOP]]
        sections[name] = t
    return {**compile_log.totals(compile_log.summarise(records), 3), "sections": sections,
            "note": "this process's builds (the devices section's subprocess not included); "
                    "cache_hits are persistent-cache loads"}


def _ms(v):
    return "-" if v is None else f"{v:.1f}"


def table(res: dict) -> str:
    d = res["device"]
    lines = [
        f"device {d['platform']} ({d['device_kind']}), {res['cores']} cores, jax {d['jax_version']}; "
        f"dt {res['dt']} s x {res['substeps']} substeps, {res['lock_passes']} welded + 1 full PGS pass of {res['sweeps']} sweeps"
        + ("  [QUICK]" if res["quick"] else ""),
        "",
        "| batch | steps | env-steps/s | compile s | 1st call s | timed s | peak MiB | fell |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for b, r in res["throughput"].items():
        lines.append(f"| {b} | {r['steps']} | {r['env_steps_per_s']:.0f} | {r['compile_s']:.1f} | "
                     f"{r['first_call_s']:.2f} | {r['run_s']:.2f} | {r['peak_mem_mb']:.0f} | "
                     f"{r['frac_fell']:.2f} |")
    ac = res.get("all_cores", {}).get("throughput", {})
    if ac:
        lines.append("all cores (" + str(res["all_cores"]["devices"]) + " devices): " + ", ".join(
            f"batch {b} {r['env_steps_per_s']:.0f}" for b, r in ac.items()) + " env-steps/s")
    if res.get("stages"):
        lines.append("stages, us per batch of " + str(res["stages"]["batch"]) + ": " + ", ".join(
            f"{k} {v:.0f}" for k, v in res["stages"]["us_per_batch"].items()))
    lines.append("")
    for name, p in res["mixes"].items():
        lines.append(
            f"{name} penetration ({p['episodes']} random-controller episodes, horizon {p['horizon']}, mean "
            f"length {p['mean_length']:.0f}): corners p95 {p['p95_penetration_m']:.3f} m, worst "
            f"{p['worst_penetration_m']:.3f} m; terrain corners p95 "
            f"{p['p95_vertex_penetration_m']:.3f} m, worst {p['worst_vertex_penetration_m']:.3f} m; "
            f"past 5 cm {100 * p['frac_past_5cm']:.1f}%, past 20 cm {100 * p['frac_past_20cm']:.1f}%;"
            f" joint-limit overshoot p95 {p['p95_limit_overshoot_rad']:.3f} rad, worst "
            f"{p['worst_limit_overshoot_rad']:.3f} rad; non-finite {p['nonfinite_episodes']}")
    g = res["gym"]
    if g is not None:
        lines.append(f"gymnasium {g['env_id']}: {g['env_steps_per_s']:.0f} env-steps/s one process "
                     f"(best of {g.get('repeats', 1)} runs of {g['steps']} steps: "
                     + " / ".join(f"{v:.0f}" for v in g.get("repeat_env_steps_per_s", []))
                     + f"; {g['episodes_ended']} resets incl.,"
                     f" {_ms(g['mean_reset_ms'])} ms each); ratio poetjax@"
                     f"{res['ratio_batch']} / (gym x {res['cores']} cores) = "
                     f"{res['ratio_vs_gymnasium_machine']:.2f} (best of paired rounds; per round "
                     + " / ".join(f"{v:.2f}" for v in res["ratio_per_round"]) + ")")
    ga_r = res["ga"]
    if ga_r is not None:
        lines.append(f"GA generation [{ga_r['label']}] P={ga_r['pop_size']} x {ga_r['rollouts']} x "
                     f"{ga_r['max_steps']} steps, flat: {ga_r['seconds_per_generation']:.2f} s "
                     f"(compile {ga_r['compile_s']:.1f} s, 1st call {ga_r['first_call_s']:.2f} s)")
    rr = res.get("run")
    if rr is not None:
        lines.append(f"Static run [{rr['preset']}] P={rr['pop_size']} x {rr['rollouts']} x "
                     f"{rr['max_steps']} steps, flat, the runner's own generations: median "
                     f"{rr['median_step_seconds']:.2f} s, at most {rr['max_step_seconds']:.2f} s over "
                     f"generations 2-{rr['generations']} ({rr['env_steps_per_s']:.0f} env-steps/s; "
                     f"generation 1 {rr['first_generation_s']:.1f} s)")
    dv = res.get("devices")
    if dv:
        kind = "forced host devices" if dv["host_devices_forced"] else f"{dv['backend']} devices"
        lines.append(f"devices ({kind}, batch {dv['batch']}): " + ", ".join(
            f"{n}: {v:.0f} env-steps/s ({dv['per_device'][n]:.0f} per device)"
            for n, v in dv["by_devices"].items()))
    cp = res.get("compiles")
    if cp:
        lines.append(f"compiling: {cp['compiles']} programs compiled, {cp['cache_hits']} loaded from "
                     f"the cache, {cp['compile_s']:.1f} s compiling + {cp['trace_lower_s']:.1f} s "
                     "tracing and lowering; by section " + ", ".join(
                         f"{n} {c['compile_s'] + c['trace_lower_s']:.1f} s"
                         for n, c in cp["sections"].items()))
    la, lb = res["loadavg_at_start"], res["loadavg_at_end"]
    if la and lb:
        lines.append(f"(1-min load average {la[0]:.1f} at start, {lb[0]:.1f} at end)")
    if res["compilation_cache_dir"]:
        lines.append(f"(compile times with the persistent cache {res['compilation_cache_dir']})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    devices.use_all_cores(args.devices)  # before jax starts: one host device per core on a CPU
    compile_cache.enable()
    if args.sharded_only:  # the subprocess of bench_host_devices: one JSON line
        r = bench_sharded(jax.random.split(jax.random.PRNGKey(args.seed), 4)[0],
                          args.devices_batch or RATIO_BATCH, args.steps or 200)
        print(json.dumps(jsonable(r)), flush=True)
        return r
    marks: list[tuple[str, int]] = []
    with compile_log.recording() as records:
        res = run(args, lambda section: marks.append((section, len(records))))
    res["compiles"] = compile_sections(records, marks)
    print(table(res), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(jsonable(res), f, indent=2, allow_nan=False)
            f.write("\n")
    return res


if __name__ == "__main__":
    main()
