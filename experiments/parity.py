"""`python -m experiments.parity`: poetjax's walker against gymnasium's Box2D walker, same episodes.

Usage::

    python -m experiments.parity --json /tmp/parity.json                 # 300 controllers
    python -m experiments.parity --controllers 32 --json /tmp/p.json     # a quick look

Both simulators play the *same episodes*: poetjax gets gymnasium's ground polyline (flat from
``box2d_walker.ParityWalker(flat=True)``, or gymnasium's own roughness-1 grass) and gymnasium's
reset push for the same seed, the default body (``morphology.DEFAULT_LEGS`` = gymnasium's legs),
the same action sequences or the same 24-40-40-4 controllers, and the 1000-step cap. Comparisons:

1. **Settled stance** (flat, push 0): hull height above the ground under it and hull angle after 60
   zero-action steps, each simulator's own reporting (gymnasium: ``hull.position.y`` minus the
   terrain height at the hull's x; poetjax: hull origin z minus the ground height). With zero
   torque Box2D's walker does not stand: it folds and falls within ~120 steps, so step 60 is
   mid-fall; the harness also reports the **held stance**, the same figures after 60 steps of an
   affine joint-holding controller (``hold_action``: hips to 0 with hull-angle feedback, knees to
   -0.1 rad: standing on straight legs; Box2D's walker stands on it indefinitely) and the
   first-rest height (step 25 of the zero-action run, the landed walker before it tips).
2. **Scripted gait** (flat, push 0): ``gait_actions`` (sinusoidal hips and knees, period 40 steps,
   legs in antiphase; it keeps Box2D's walker up and moves it ~1.8 m) for 200 steps; RMS
   difference of hull x, y and angle over the steps both simulators are still running, and each
   side's fall step.
3. **Random controllers**: ``--controllers`` weight vectors U(-1, 1) (``poetjax.policy.init``), one
   episode each on flat ground and on grass (gymnasium seed = index + ``--seed``): fall rate,
   episode length and return (median, quartiles, two-sample KS statistic), and per-episode
   agreement (both fall / both survive). The gymnasium side runs one process per core.

4. **gymnasium's heuristic** (``heuristic_walk``): gymnasium's own walking controller, closed loop
   on each simulator's observation, flat ground, seeds 0 and 1: return, steps and distance.
5. **One-step gaps** (``one_step_gaps``): along Box2D's held-stance run, every Box2D state is
   copied into poetjax (generalised coordinates and velocities) and stepped once with the same
   action; the RMS difference of the resulting generalised velocities per dof, over all steps and
   split by whether Box2D reports a lower leg on the ground. A gap that survives from identical
   states is the dynamics' own, not an accumulated divergence.
6. **Tracking** (``heuristic_tracking``): gymnasium's heuristic from Box2D's own state at step 30
   (one bent leg down), both simulators on: the steps until hull x / height differ by 2 cm or an
   angle by 0.05 rad, and the largest gaps.

The JSON has a section per comparison and ``"physics"``: the poetjax commit and the hashes of the
physics sources the figures belong to.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import box2d_walker as b2
from poetjax import compile_cache, contacts, env, morphology, policy, terrain, walker

STANCE_STEPS = 60
REST_STEP = 25
GAIT_STEPS = 200
GAIT_PERIOD = 40  # env steps (0.8 s)


# ---- controllers and action sequences shared by both sides ---------------------------------------

# The held stance: an affine joint-holding controller a = obs @ HOLD_M + HOLD_C (hips PD to 0 plus
# 3 x hull angle, which keeps Box2D's walker upright; knees PD to -0.1 rad, their upper limit,
# i.e. standing on straight legs). Box2D's walker stands on it indefinitely (2.556 m, angle < 0.06).
HOLD_KP, HOLD_KD, HOLD_KH, HOLD_KNEE = 4.0, 0.5, 3.0, -0.1


def _hold() -> tuple[np.ndarray, np.ndarray]:
    m, c = np.zeros((24, 4), np.float32), np.zeros(4, np.float32)
    for j, (q, qd, knee) in enumerate(((4, 5, False), (6, 7, True), (9, 10, False),
                                       (11, 12, True))):
        m[q, j], m[qd, j] = -HOLD_KP, -HOLD_KD
        if knee:  # the knee observation is angle + 1
            c[j] = HOLD_KP * (HOLD_KNEE + 1.0)
        else:
            m[0, j] = HOLD_KH
    return m, c


HOLD_M, HOLD_C = _hold()


def hold_action(obs: np.ndarray) -> np.ndarray:
    """The held-stance controller's action (4,) for obs (24,) (numpy; poetjax runs the same
    formula in jax)."""
    return np.asarray(obs, np.float32) @ HOLD_M + HOLD_C


def gait_actions(steps: int = GAIT_STEPS, period: int = GAIT_PERIOD) -> np.ndarray:
    """A fixed periodic action sequence (steps, 4) float32: hips 0.3 sin(wt), knees
    0.6 sin(wt - pi/2), the right leg half a period behind the left. Chosen from a grid of 243
    (amplitudes, knee offsets, periods, phases) as the one that keeps Box2D's walker up for 200
    steps under pushes of 0 and +-1 N (fresh worlds) and moves it furthest (~1.8 m)."""
    t = np.arange(steps, dtype=np.float64)
    w = 2.0 * np.pi / period
    leg = lambda ph: (0.3 * np.sin(w * t + ph), 0.6 * np.sin(w * t + ph - np.pi / 2))
    (hl, kl), (hr, kr) = leg(0.0), leg(np.pi)
    return np.stack([hl, kl, hr, kr], -1).astype(np.float32)


# ---- poetjax side -----------------------------------------------------------------------------

def gym_polyline(terrain_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """gymnasium's ground (terrain_y (200,) at x = i * TERRAIN_STEP) as poetjax's polyline
    (tx, ty) (800,) float32: each grid point repeated POINTS_PER_STEP times, as poetjax's grass."""
    y = np.asarray(terrain_y, np.float32)
    if y.shape != (terrain.TERRAIN_LENGTH,):
        raise ValueError(f"terrain_y: shape {y.shape} is invalid: must be "
                         f"({terrain.TERRAIN_LENGTH},)")
    k = terrain.POINTS_PER_STEP
    return np.repeat(terrain.GRID_X, k), np.repeat(y, k)


def initial_states(terrain_ys: np.ndarray, pushes: np.ndarray,
                   legs: np.ndarray | None = None) -> env.WalkerState:
    """Batched poetjax episodes (N,) before their reset step on gymnasium's ground
    (terrain_ys (N, 200)) with gymnasium's reset pushes (N,) N; legs (8,) default body."""
    terrain_ys = np.asarray(terrain_ys)
    n = terrain_ys.shape[0]
    polys = [gym_polyline(y) for y in terrain_ys]
    tx = jnp.asarray(np.stack([p[0] for p in polys]))
    ty = jnp.asarray(np.stack([p[1] for p in polys]))
    legs = jnp.asarray(morphology.DEFAULT_LEGS if legs is None else legs, jnp.float32)
    st = jax.vmap(env.init, (0, None, None))(jax.random.split(jax.random.PRNGKey(0), n), legs,
                                             terrain.flat())
    return st.replace(tx=tx, ty=ty, push=jnp.asarray(pushes, jnp.float32).reshape(n))


def _pose(s: env.WalkerState) -> jax.Array:
    q = s.phys.q
    return jnp.stack([q[0], q[1], q[2], contacts.surface_height(s.tx, s.ty, q[0])])


@jax.jit
def _play(states: env.WalkerState, actions: jax.Array):
    """Reset step, then actions (N, T, 4) in order: poses (N, T + 1, 4), done (N, T + 1). The
    reset step is the scan's first trip (a step of an ``env.init`` state ignores its action), so
    the program holds one copy of the physics."""
    stp = jax.vmap(env.step)

    def body(s, a):
        s = stp(s, a)
        return s, (jax.vmap(_pose)(s), s.done)

    acts = jnp.concatenate([jnp.zeros_like(actions[:, :1]), actions], 1)
    s, (poses, done) = jax.lax.scan(body, states, jnp.swapaxes(acts, 0, 1))
    return jnp.swapaxes(poses, 0, 1), jnp.swapaxes(done, 0, 1), s


@jax.jit
def _run_controllers(states: env.WalkerState, weights: jax.Array, max_steps: jax.Array):
    """Closed-loop episodes to their ends; ``max_steps`` traced (one program for every horizon)."""
    act = jax.vmap(policy.apply)
    stp = jax.vmap(functools.partial(env.step, max_steps=max_steps))
    s = stp(states, jnp.zeros((weights.shape[0], 4)))  # the reset step
    return jax.lax.while_loop(lambda s: jnp.any(~s.done), lambda s: stp(s, act(weights, s.obs)), s)


def poetjax_play(terrain_ys, pushes, actions) -> dict:
    """Action sequences (N, T, 4) on gymnasium's ground and pushes in poetjax: pose (N, T + 1, 4)
    hull x, z, angle, ground height; done (N, T + 1); length (N,); fell (N,)."""
    poses, done, s = _play(initial_states(terrain_ys, pushes), jnp.asarray(actions, jnp.float32))
    return {"pose": np.asarray(poses, np.float64), "done": np.asarray(done),
            "length": np.asarray(s.t), "fell": np.asarray(s.fell)}


def poetjax_controllers(terrain_ys, pushes, weights, max_steps: int = env.MAX_STEPS) -> dict:
    """Controllers (N, 2720), one episode each on gymnasium's ground and push: ret, length, fell,
    finished, final_x (N,) numpy."""
    s = _run_controllers(initial_states(terrain_ys, pushes), jnp.asarray(weights, jnp.float32),
                         jnp.int32(max_steps))
    return {"ret": np.asarray(s.ret, np.float64), "length": np.asarray(s.t),
            "fell": np.asarray(s.fell), "finished": np.asarray(s.finished),
            "final_x": np.asarray(s.phys.q[:, 0], np.float64)}


# ---- comparisons ---------------------------------------------------------------------------------

def _flat_y() -> np.ndarray:
    return np.full(terrain.TERRAIN_LENGTH, b2.bw.TERRAIN_HEIGHT)


def _stance_figures(pose: np.ndarray, step: int) -> dict:
    p = pose[min(step, len(pose) - 1)]
    return {"height": float(p[1] - p[3]), "angle": float(p[2])}


def settled_stance(gym_env: b2.ParityWalker | None = None) -> dict:
    """Stance figures on flat ground, push 0, default body: per simulator ``zero`` (after 60
    zero-action steps), ``rest`` (zero action, step 25) and ``held`` (after 60 steps of ``hold_action``),
    each {height (m), angle (rad)}; ``gap`` = poetjax - gymnasium of each."""
    zeros = np.zeros((GAIT_STEPS, 4), np.float32)
    g_zero = b2.episode(0, "flat", actions=zeros, push=0.0, trajectory=True, env=gym_env)["pose"]
    g_hold = b2.episode(0, "flat", controller=hold_action, push=0.0, max_steps=STANCE_STEPS,
                        trajectory=True, env=gym_env)["pose"]
    y = _flat_y()[None]
    p_zero = poetjax_play(y, [0.0], zeros[None])["pose"][0]
    p_hold = _poetjax_hold_pose(y, STANCE_STEPS)
    out = {}
    for name, g, p, step in (("zero", g_zero, p_zero, STANCE_STEPS),
                             ("rest", g_zero, p_zero, REST_STEP),
                             ("held", g_hold, p_hold, STANCE_STEPS)):
        gs, ps = _stance_figures(g, step), _stance_figures(p, step)
        out[name] = {"gymnasium": gs, "poetjax": ps,
                     "gap": {k: ps[k] - gs[k] for k in gs}}
    out["gym_zero_action_fall_step"] = int(len(g_zero) - 1) if len(g_zero) - 1 < GAIT_STEPS else None
    return out


LIMP_STEPS = (25, 60)  # steps of the limp comparisons at which hull heights are compared
KNEEL_STEP = 20  # ... and knee angles


def _limp_figures(heights, knees) -> dict:
    """{height_25, height_60 (m), knees_20 (rad, the two knees)} of a limp run: hull height above
    the ground (T + 1,) and knee angles (T + 1, 2) from the start state on."""
    out = {f"height_{t}": float(heights[min(t, len(heights) - 1)]) for t in LIMP_STEPS}
    out[f"knees_{KNEEL_STEP}"] = [float(k) for k in knees[min(KNEEL_STEP, len(knees) - 1)]]
    return out


def _box2d_started(legs=None, assembled: bool = False) -> tuple[b2.ParityWalker, np.ndarray]:
    """gymnasium's walker with ``legs`` on flat ground, seed 0, push 0, after its reset step (zero
    action), from gymnasium's spawn or, ``assembled``, from poetjax's start (``b2.assemble`` at
    the parity clearance), and its first observation (24,)."""
    e = b2.ParityWalker(flat=True, legs=legs)
    e.reset(seed=0, options={"push": 0.0})
    if assembled:
        b2.assemble(e, walker.CONTACT_SKIN + 0.01)
    obs = e.step(np.zeros(4))[0]  # the reset step
    return e, obs


def _poetjax_started(legs=None) -> env.WalkerState:
    """poetjax's walker (a batch of one) with ``legs`` on gymnasium's flat ground, push 0, after
    its reset step: the state a Box2D state is copied into (``physics_of``)."""
    return _step_one(initial_states(_flat_y()[None], [0.0], legs), jnp.zeros(4))


def limp_walker(steps: int = max(LIMP_STEPS), legs=None) -> dict:
    """Zero action (zero motor torque) on flat ground, push 0, default body (or ``legs`` (8,) px in
    both simulators), from two starts that
    both simulators share: ``box2d_reset``, Box2D's own state after its reset step (gymnasium's
    dislocated spawn leaves the knees at -0.88 rad there), copied into poetjax; and ``assembled``,
    each simulator's walker with every joint satisfied at angle 0 (poetjax's start,
    ``box2d_walker.assemble``). Per start and simulator: ``_limp_figures``; ``gap`` = poetjax -
    gymnasium heights."""
    out = {}
    for start in ("box2d_reset", "assembled"):
        e, _ = _box2d_started(legs, assembled=start == "assembled")
        q0, qd0 = box2d_generalized(e)
        s = _poetjax_started(legs)
        if start == "box2d_reset":
            s = s.replace(phys=physics_of(q0, qd0))
        ground = float(b2.bw.TERRAIN_HEIGHT)
        gh, gk, ph, pk = [q0[1] - ground], [q0[[4, 6]]], [], []
        ph.append(float(s.phys.q[0, 1]) - ground)
        pk.append(np.asarray(s.phys.q[0, [4, 6]]))
        try:
            for _ in range(int(steps)):
                e.step(np.zeros(4))
                s = _step_one(s, jnp.zeros(4))
                g, _ = box2d_generalized(e)
                gh.append(g[1] - ground)
                gk.append(g[[4, 6]])
                ph.append(float(s.phys.q[0, 1]) - ground)
                pk.append(np.asarray(s.phys.q[0, [4, 6]]))
        finally:
            e.close()
        gf, pf = _limp_figures(gh, gk), _limp_figures(ph, pk)
        out[start] = {"gymnasium": gf, "poetjax": pf,
                      "gap": {f"height_{t}": pf[f"height_{t}"] - gf[f"height_{t}"]
                              for t in LIMP_STEPS}}
    return out


REPLAY_TOL = {"x": 0.05, "angle": 0.05, "joint": 0.2}  # m, rad, rad: ``open_loop_replay``'s "parted"


def open_loop_replay(weights, legs=None, steps: int = 300) -> dict:
    """A controller (2720,) on body ``legs`` (8,) px (default: gymnasium's) in Box2D from the
    assembled start (flat, push 0), its actions recorded, then replayed open-loop in poetjax from
    Box2D's state after the reset step: how soon the two simulators part when neither can correct
    (the closed-loop scores compare controllers that correct; these compare the physics alone).
    Returns per-step generalised positions ``box2d`` / ``poetjax`` (n, 7), the ``actions`` (T, 4),
    the mean clipped |action| (``torque``, 1 = every motor at full torque on every step) and the
    first step each of hull x, hull angle and the largest joint angle differs by more than
    ``REPLAY_TOL`` (``parted``, None where it never does while both run)."""
    weights = np.asarray(weights, np.float32)
    e, obs = _box2d_started(legs, assembled=True)
    q0, qd0 = box2d_generalized(e)
    acts, gq = [], [q0]
    for _ in range(int(steps)):
        a = b2.policy_apply(weights, obs)
        acts.append(a)
        obs, _, terminated, _, _ = e.step(a)
        gq.append(box2d_generalized(e)[0])
        if terminated:
            break
    e.close()
    s = _poetjax_started(legs).replace(phys=physics_of(q0, qd0))
    pq = [np.asarray(s.phys.q[0])]
    for a in acts:
        s = _step_one(s, jnp.asarray(a))
        pq.append(np.asarray(s.phys.q[0]))
        if bool(s.done[0]):
            break
    gq, pq = np.asarray(gq, np.float64), np.asarray(pq, np.float64)
    n = min(len(gq), len(pq))
    d = np.abs(gq[:n] - pq[:n])
    first = lambda m: int(np.flatnonzero(m)[0]) if m.any() else None  # noqa: E731
    return {"box2d": gq, "poetjax": pq, "actions": np.asarray(acts),
            "torque": float(np.mean(np.clip(np.abs(acts), 0.0, 1.0))),
            "parted": {"x": first(d[:, 0] > REPLAY_TOL["x"]),
                       "angle": first(d[:, 2] > REPLAY_TOL["angle"]),
                       "joint": first(d[:, 3:].max(1) > REPLAY_TOL["joint"])}}


@functools.partial(jax.jit, static_argnames="steps")
def _hold_scan(states, steps: int):
    """The hold controller from ``env.init`` states: poses (steps + 1, 4) of walker 0 after the
    reset step (the scan's first trip: its action is ignored; one copy of the physics) and each
    step after it."""
    stp = jax.vmap(env.step)
    m, c = jnp.asarray(HOLD_M), jnp.asarray(HOLD_C)

    def body(s, _):
        s = stp(s, s.obs @ m + c)
        return s, jax.vmap(_pose)(s)

    _, poses = jax.lax.scan(body, states, None, length=steps + 1)
    return poses[:, 0]


def _poetjax_hold_pose(terrain_ys, steps):
    return np.asarray(_hold_scan(initial_states(terrain_ys, [0.0]), steps), np.float64)


def _rms(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2))) if len(a) else math.nan


def scripted_gait(gym_env: b2.ParityWalker | None = None, steps: int = GAIT_STEPS) -> dict:
    """``gait_actions`` on flat ground, push 0: RMS differences (m, m, rad) of hull x, y, angle over
    the steps both are running, the final x of each, and each side's fall step (None: no fall)."""
    acts = gait_actions(steps)
    g = b2.episode(0, "flat", actions=acts, push=0.0, trajectory=True, env=gym_env)
    p = poetjax_play(_flat_y()[None], [0.0], acts[None])
    n = min(len(g["pose"]), int(p["length"][0]) + 1)
    gp, pp = g["pose"][:n], p["pose"][0, :n]
    return {"steps": steps, "compared_steps": n - 1,
            "rms": {"x": _rms(gp[:, 0], pp[:, 0]),
                    "y": _rms(gp[:, 1] - gp[:, 3], pp[:, 1] - pp[:, 3]),
                    "angle": _rms(gp[:, 2], pp[:, 2])},
            "final_x": {"gymnasium": float(g["pose"][-1, 0]), "poetjax": float(p["pose"][0, -1, 0])},
            "fall_step": {"gymnasium": g["length"] if g["fell"] else None,
                          "poetjax": int(p["length"][0]) if bool(p["fell"][0]) else None}}


@jax.jit
def _step_batch(s: env.WalkerState, a: jax.Array, max_steps: jax.Array) -> env.WalkerState:
    return jax.vmap(functools.partial(env.step, max_steps=max_steps))(s, a[None])


def _step_one(s: env.WalkerState, a: jax.Array, max_steps: int = env.MAX_STEPS) -> env.WalkerState:
    """One env step of a batch of one. ``max_steps`` is always passed in, traced, so every horizon
    shares one program (a default left out of a jitted call would be a constant of its own)."""
    return _step_batch(s, a, jnp.int32(max_steps))


def heuristic_walk(seeds=(0, 1), max_steps: int = env.MAX_STEPS) -> dict:
    """gymnasium's own walking controller (``BipedalWalkerHeuristics``, a state machine closed on
    the observation) on flat ground in both simulators, per seed with gymnasium's reset push:
    {seed: {side: {ret, length, fell, final_x}}}. Box2D's walker walks with it; whether poetjax's
    does is a direct test that a gait which works in Box2D works here."""
    from gymnasium.envs.box2d.bipedal_walker import BipedalWalkerHeuristics

    out = {}
    for seed in seeds:
        g = b2.episode(int(seed), "flat", controller=BipedalWalkerHeuristics().step_heuristic,
                       max_steps=max_steps)
        h = BipedalWalkerHeuristics()
        # the reset step (t = 0, so max_steps cannot end it), in the same program as the rest
        s = _step_one(initial_states(_flat_y()[None], [g["push"]]), jnp.zeros(4), max_steps)
        while not bool(s.done[0]):  # env.step ends the episode at max_steps
            a = np.clip(h.step_heuristic(np.asarray(s.obs[0], np.float64)), -1.0, 1.0)
            s = _step_one(s, jnp.asarray(a, jnp.float32), max_steps)
        out[int(seed)] = {
            "gymnasium": {"ret": float(g["ret"]), "length": float(g["length"]),
                          "final_x": float(g["final_x"]), "fell": bool(g["fell"])},
            "poetjax": {"ret": float(s.ret[0]), "length": float(s.t[0]),
                        "final_x": float(s.phys.q[0, 0]), "fell": bool(s.fell[0])}}
    return out


def heuristic_tracking(start: int = 30, steps: int = 70, seed: int = 0) -> dict:
    """gymnasium's heuristic controller on flat ground (push 0): Box2D runs it to step ``start``
    (past gymnasium's dislocated start, docs/design.md), then both simulators continue from Box2D's
    state with their own copy of the controller for ``steps`` steps. {start, steps, max_gap: {x,
    height, angle, joints} (m / rad, largest over the steps), tracked_steps (steps before any gap
    exceeds 2 cm / 0.05 rad), final_x: {gymnasium, poetjax}}: how long the physics agree on a
    closed-loop gait from one state."""
    import copy
    from gymnasium.envs.box2d.bipedal_walker import BipedalWalkerHeuristics

    e = b2.ParityWalker(flat=True)
    og, _ = e.reset(seed=seed, options={"push": 0.0})
    hg = BipedalWalkerHeuristics()
    for _ in range(int(start)):
        og, *_ = e.step(hg.step_heuristic(og))
    hp = copy.deepcopy(hg)
    q0, qd0 = box2d_generalized(e)
    s = _poetjax_started().replace(phys=physics_of(q0, qd0))
    op, gaps = og.copy(), []
    for _ in range(int(steps)):
        og, _, term, *_ = e.step(hg.step_heuristic(og))
        s = _step_one(s, jnp.asarray(np.clip(hp.step_heuristic(op), -1, 1), jnp.float32))
        op = np.asarray(s.obs[0], np.float64)
        if term or bool(s.done[0]):
            break
        d = np.abs(np.asarray(s.phys.q[0], np.float64) - box2d_generalized(e)[0])
        gaps.append([d[0], d[1], d[2], d[3:].max()])
    g = np.asarray(gaps).reshape(-1, 4)
    bad = (g[:, :2] > 0.02).any(1) | (g[:, 2:] > 0.05).any(1)
    return {"start": int(start), "steps": len(g),
            "max_gap": dict(zip(("x", "height", "angle", "joints"), g.max(0).tolist())),
            "tracked_steps": int(np.argmax(bad)) if bad.any() else len(g),
            "final_x": {"gymnasium": float(e.hull.position.x), "poetjax": float(s.phys.q[0, 0])}}


DOF_NAMES = ("hull vx", "hull vz", "hull omega", "hip 1", "knee 1", "hip 2", "knee 2")


def box2d_generalized(e: b2.ParityWalker) -> tuple[np.ndarray, np.ndarray]:
    """Box2D walker state as poetjax's generalised coordinates q, qd (7,) float32: hull origin x,
    y, angle, then hip / knee angles of gymnasium's legs in order (the observation's order); the
    hull origin's velocity from Box2D's centre-of-mass velocity (v_origin = v_com - w x r)."""
    h = e.hull
    w = float(h.angularVelocity)
    r = h.GetWorldVector(h.localCenter)
    v = h.linearVelocity
    q = [h.position.x, h.position.y, h.angle] + [j.angle for j in e.joints]
    qd = [v.x + w * r[1], v.y - w * r[0], w] + [j.speed for j in e.joints]
    return np.asarray(q, np.float32), np.asarray(qd, np.float32)


def physics_of(q: np.ndarray, qd: np.ndarray) -> walker.Physics:
    """poetjax's physics state (batch of 1) at generalised q, qd (7,), e.g. a Box2D state from
    ``box2d_generalized``; no stored constraint forces (a cold warm start)."""
    return walker.Physics(q=jnp.asarray(q)[None], qd=jnp.asarray(qd)[None],
                          lam=jnp.zeros((1, walker.NUM_LAM)))


def one_step_gaps(steps: int = STANCE_STEPS) -> dict:
    """Per-dof RMS gap of poetjax's generalised velocities after one env step from Box2D's own
    state, along Box2D's held-stance run (flat, push 0): {steps, dofs, rms_qd_gap: {all,
    foot_contact, no_contact}: (7,) lists (None where no step is in that group), contact_steps}.
    poetjax's solver warm start is its own solution of the same step (the step is taken twice)."""
    e = b2.ParityWalker(flat=True)
    obs, _ = e.reset(seed=0, options={"push": 0.0})
    base = _step_one(initial_states(_flat_y()[None], [0.0]), jnp.zeros(4))  # started, push spent
    gaps, touch = [], []
    for _ in range(int(steps)):
        a = hold_action(obs)
        q0, qd0 = box2d_generalized(e)
        obs, *_ = e.step(a)
        _, qd1 = box2d_generalized(e)
        ph = physics_of(q0, qd0)
        s = base.replace(phys=ph)
        warm = _step_one(s, jnp.asarray(a)).phys.lam
        nxt = _step_one(s.replace(phys=ph.replace(lam=warm)), jnp.asarray(a))
        gaps.append(np.asarray(nxt.phys.qd[0], np.float64) - qd1)
        touch.append(bool(e.legs[1].ground_contact or e.legs[3].ground_contact))
    g, m = np.asarray(gaps), np.asarray(touch)
    rms = lambda sel: np.sqrt((g[sel] ** 2).mean(0)).tolist() if sel.any() else None
    return {"steps": int(steps), "dofs": list(DOF_NAMES), "contact_steps": int(m.sum()),
            "rms_qd_gap": {"all": rms(np.ones_like(m)), "foot_contact": rms(m),
                           "no_contact": rms(~m)}}


def ks_statistic(a, b) -> float:
    """Two-sample Kolmogorov-Smirnov statistic: the largest gap between the empirical CDFs."""
    a, b = np.sort(np.asarray(a, np.float64)), np.sort(np.asarray(b, np.float64))
    if len(a) == 0 or len(b) == 0:
        raise ValueError("ks_statistic: both samples must be non-empty")
    grid = np.concatenate([a, b])
    fa = np.searchsorted(a, grid, side="right") / len(a)
    fb = np.searchsorted(b, grid, side="right") / len(b)
    return float(np.max(np.abs(fa - fb)))


def _dist(x) -> dict:
    q1, med, q3 = np.percentile(np.asarray(x, np.float64), [25, 50, 75])
    return {"q1": float(q1), "median": float(med), "q3": float(q3)}


def random_controllers(n: int, seed: int = 0, processes: int | None = None,
                       max_steps: int = env.MAX_STEPS, terrains=b2.TERRAINS) -> dict:
    """n random controllers (``policy.init(PRNGKey(seed), n)``), one episode each per terrain on
    gymnasium's episode seeds seed + i: per terrain the fall rate, length and return distributions
    of both sides, KS statistics, per-episode agreement and the seconds each side took."""
    weights = np.asarray(policy.init(jax.random.PRNGKey(seed), n))
    seeds = [seed + i for i in range(n)]
    out = {"controllers": n, "seed": seed, "max_steps": max_steps}
    with b2.make_pool(processes) as pool:
        for kind in terrains:
            t0 = time.perf_counter()
            g = b2.episodes(b2.controller_tasks(weights, seeds, kind, max_steps), pool=pool)
            t_gym = time.perf_counter() - t0
            ground = [b2.terrain_and_push(s, kind) for s in seeds]
            t0 = time.perf_counter()
            p = poetjax_controllers(np.stack([x["terrain_y"] for x in ground]),
                                    np.array([x["push"] for x in ground]), weights, max_steps)
            t_pj = time.perf_counter() - t0
            pushes = np.array([x["push"] for x in ground])
            if not np.allclose(pushes, [r["push"] for r in g]):
                raise RuntimeError("gymnasium's push differs between replays of the same seed")
            side = {"gymnasium": {k: np.array([r[k] for r in g]) for k in ("ret", "length", "fell")},
                    "poetjax": {k: p[k] for k in ("ret", "length", "fell")}}
            res = {}
            for name, s in side.items():
                res[name] = {"fall_rate": float(np.mean(s["fell"])), "length": _dist(s["length"]),
                             "return": _dist(s["ret"])}
            gf, pf = side["gymnasium"]["fell"].astype(bool), side["poetjax"]["fell"].astype(bool)
            res["ks"] = {"length": ks_statistic(side["gymnasium"]["length"], side["poetjax"]["length"]),
                         "return": ks_statistic(side["gymnasium"]["ret"], side["poetjax"]["ret"])}
            res["agreement"] = {"both_fall": float(np.mean(gf & pf)),
                                "both_survive": float(np.mean(~gf & ~pf)),
                                "return_correlation": float(np.corrcoef(side["gymnasium"]["ret"],
                                                                        side["poetjax"]["ret"])[0, 1])}
            res["fall_rate_gap_points"] = 100.0 * (res["poetjax"]["fall_rate"]
                                                   - res["gymnasium"]["fall_rate"])
            gm = res["gymnasium"]["length"]["median"]
            res["median_length_ratio"] = res["poetjax"]["length"]["median"] / gm if gm else math.nan
            res["seconds"] = {"gymnasium": t_gym, "poetjax": t_pj}
            out[kind] = res
    return out


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def physics_fingerprint() -> dict:
    """sha256 (first 12 hex digits) of the physics sources the figures depend on, so a JSON
    names the physics it measured even from an uncommitted tree."""
    import hashlib
    import poetjax
    root = Path(poetjax.__file__).parent
    return {name: hashlib.sha256((root / name).read_bytes()).hexdigest()[:12]
            for name in ("walker.py", "contacts.py", "solver.py", "env.py")}


def table(res: dict) -> str:
    """The short printed table of a result dict."""
    lines = ["measure                         gymnasium   poetjax     gap"]
    st = res.get("stance")
    if st:
        for name, label in (("zero", "zero action, step 60"), ("rest", "zero action, step 25"),
                            ("held", "held stance, step 60")):
            g, p = st[name]["gymnasium"], st[name]["poetjax"]
            lines.append(f"hull height (m), {label:14s} {g['height']:9.3f} {p['height']:9.3f} "
                         f"{p['height'] - g['height']:+8.3f}")
            lines.append(f"hull angle (rad), {label:13s} {g['angle']:9.3f} {p['angle']:9.3f} "
                         f"{p['angle'] - g['angle']:+8.3f}")
    for start, lp in (res.get("limp") or {}).items():
        for t in LIMP_STEPS:
            g, p = lp["gymnasium"][f"height_{t}"], lp["poetjax"][f"height_{t}"]
            lines.append(f"limp from {start:11s}, height step {t}: {g:9.3f} {p:9.3f} {p - g:+8.3f}")
    ga = res.get("gait")
    if ga:
        r = ga["rms"]
        lines.append(f"gait {ga['compared_steps']} steps RMS: x {r['x']:.3f} m, y {r['y']:.3f} m, "
                     f"angle {r['angle']:.3f} rad; final x {ga['final_x']['gymnasium']:.2f} / "
                     f"{ga['final_x']['poetjax']:.2f}; falls {ga['fall_step']['gymnasium']} / "
                     f"{ga['fall_step']['poetjax']}")
    for seed, h in (res.get("heuristic") or {}).items():
        g, p = h["gymnasium"], h["poetjax"]
        lines.append(f"gymnasium heuristic, seed {seed}: return {g['ret']:.1f} / {p['ret']:.1f}, "
                     f"final x {g['final_x']:.2f} / {p['final_x']:.2f} m after {g['length']:.0f} / "
                     f"{p['length']:.0f} steps (Box2D / poetjax)")
    tr = res.get("tracking")
    if tr:
        lines.append(f"heuristic from Box2D's state at step {tr['start']}: tracked "
                     f"{tr['tracked_steps']} of {tr['steps']} steps (2 cm / 0.05 rad); final x "
                     f"{tr['final_x']['gymnasium']:.2f} / {tr['final_x']['poetjax']:.2f} m")
    os_ = res.get("one_step")
    if os_:
        for group in ("foot_contact", "no_contact"):
            gap = os_["rms_qd_gap"][group]
            if gap is not None:
                lines.append(f"one-step qd gap from Box2D's states ({group}): " + ", ".join(
                    f"{n} {v:.3f}" for n, v in zip(os_["dofs"], gap)))
    rc = res.get("random")
    if rc:
        for kind in b2.TERRAINS:
            if kind not in rc:
                continue
            r = rc[kind]
            g, p = r["gymnasium"], r["poetjax"]
            lines.append(f"{kind}: fall rate {100 * g['fall_rate']:9.1f}% {100 * p['fall_rate']:8.1f}% "
                         f"{r['fall_rate_gap_points']:+7.1f} pts")
            for k in ("length", "return"):
                lines.append(f"{kind}: {k} median [q1, q3] {g[k]['median']:8.1f} "
                             f"[{g[k]['q1']:.1f}, {g[k]['q3']:.1f}]  {p[k]['median']:8.1f} "
                             f"[{p[k]['q1']:.1f}, {p[k]['q3']:.1f}]  KS {r['ks'][k]:.2f}")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--controllers", type=int, default=300, help="random controllers (default 300)")
    ap.add_argument("--seed", type=int, default=0,
                    help="weights key PRNGKey(seed); gymnasium episode seeds seed + i")
    ap.add_argument("--processes", type=int, default=None,
                    help="gymnasium worker processes (default: one per core)")
    ap.add_argument("--max-steps", type=int, default=env.MAX_STEPS)
    ap.add_argument("--skip-random", action="store_true", help="stance and gait only")
    a = ap.parse_args(argv)
    if a.controllers < 2:
        ap.error(f"--controllers = {a.controllers} is invalid: must be >= 2")
    if a.max_steps < 1:
        ap.error(f"--max-steps = {a.max_steps} is invalid: must be >= 1")
    res = {"physics": {"poetjax_commit": _commit(), "sources_sha256": physics_fingerprint(),
                       "gymnasium": __import__("gymnasium").__version__}}
    where = compile_cache.enable()  # a rerun loads every section's programs
    t0 = time.perf_counter()
    sections = [("stance", settled_stance), ("limp", limp_walker), ("gait", scripted_gait),
                ("heuristic", heuristic_walk), ("tracking", heuristic_tracking),
                ("one_step", one_step_gaps)]
    if not a.skip_random:
        sections.append(("random", lambda: random_controllers(a.controllers, a.seed, a.processes,
                                                              a.max_steps)))
    for i, (name, run) in enumerate(sections):
        print(f"[parity] {i + 1}/{len(sections)} {name}: both simulators (poetjax compiles its "
              f"programs first: 20-60 s on a CPU, less from the cache {where})", flush=True)
        res[name] = run()
    res["seconds"] = time.perf_counter() - t0
    print(table(res), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
    return res


if __name__ == "__main__":
    main()
