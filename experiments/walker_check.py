"""`python -m experiments.walker_check`: check a learnt walker on fresh episodes and export it.

Usage::

    python -m experiments.learn --out docs/learning/es_walk --report      # writes final_theta.npz
    python -m experiments.walker_check docs/learning/es_walk/final_theta.npz --key poetjax_seed2 \\
        --out docs/learning/walker.npz --gif docs/learning/walker.gif

Reads one controller (2720,) from an ``.npz`` (``--key``: its array name, e.g. ``learn``'s
``poetjax_seed<s>``; or a walker file with ``weights`` and ``legs``), plays ``--rollouts`` fresh
episodes (key ``PRNGKey(--seed)``, none of the ES's training keys) on flat ground for ``--steps``
steps with the body given (default: the default body, ``morphology.DEFAULT_LEGS``) and writes

* ``OUT`` (.npz): ``weights`` (2720,) float32 and ``legs`` (8,) float32, the walker itself;
* ``OUT`` with ``.json``: the episodes' returns, lengths, final hull x, falls, their mean return and
  whether it reaches POET's reproduction criterion (mean return >= 200 over 4 rollouts of 1000
  steps on flat ground, ``CRITERION``);
* under ``"episode0"``: where the first episode's return comes from (``return_parts``): the
  hull's distance, the motors' torque, the hull angle and a fall, with the mean action magnitude
  and speed (a gait at full torque pays ~112 of a 1000-step episode), from a replay of that
  episode step by step (``render.rollout_frames``, another program than the batched
  evaluation's: float32 round-off between the two grows over a long episode, and a full-torque
  gait's action signs amplify it, so its return can differ from ``returns[0]`` by tens of points);
  ``distance_rewards``: every episode's hull distance, 130 / SCALE * (final x - start), of which
  the rest of its return is the torque, the hull angle and a fall;
* ``--gif``: that episode, drawn every ``--every``-th step (``poetjax.render``);
* ``--box2d``: the same controller and number of episodes in gymnasium's Box2D walker too (exactly
  flat ground, ``box2d_walker.ParityWalker`` with the same legs; gymnasium episode seeds
  ``--seed`` + i), recorded under ``"box2d"`` in the JSON: does what was learnt here walk there?
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from poetjax import compile_cache, env, evaluate, morphology, policy, render, terrain, walker
from poetjax.runfiles import write_json_atomic

CRITERION = 200.0  # POET's "solved": mean return over 4 rollouts of 1000 steps, flat ground


def load_controller(path: Path, key: str | None) -> tuple[np.ndarray, np.ndarray | None]:
    """(weights (2720,) float32, legs (8,) or None) from an .npz: array ``key``, or a walker
    file's ``weights`` / ``legs``. Raises ValueError naming what is missing or misshapen."""
    with np.load(path) as d:
        name = key or ("weights" if "weights" in d.files else None)
        if name is None or name not in d.files:
            raise ValueError(f"{path}: no array {name!r} (--key); it holds {sorted(d.files)}")
        w = np.asarray(d[name], np.float32)
        legs = np.asarray(d["legs"], np.float32) if key is None and "legs" in d.files else None
    if w.shape != (policy.NUM_WEIGHTS,):
        raise ValueError(f"{path}[{name!r}]: shape {w.shape} is invalid: must be "
                         f"({policy.NUM_WEIGHTS},)")
    return w, legs


def check(weights: np.ndarray, legs: np.ndarray, seed: int = 0, rollouts: int = 4,
          steps: int = env.MAX_STEPS) -> dict:
    """Fresh episodes of one walker on flat ground: per-episode returns, lengths, final hull x,
    its distance reward and falls, the mean return and whether it meets ``CRITERION``."""
    st = evaluate.episodes(jax.random.PRNGKey(seed), jnp.asarray(weights)[None],
                           jnp.asarray(legs)[None], terrain.flat(), rollouts, steps)
    ret = np.asarray(st.ret[0], np.float64)
    return {"eval_seed": int(seed), "rollouts": int(rollouts), "steps": int(steps),
            "returns": ret.tolist(), "mean_return": float(ret.mean()),
            "lengths": np.asarray(st.length[0]).tolist(),
            "final_x": np.asarray(st.final_x[0], np.float64).tolist(),
            "distance_rewards": _distance_reward(np.asarray(st.final_x[0], np.float64)
                                                 - terrain.START_X).tolist(),
            "fell": np.asarray(st.fell[0]).tolist(),
            "meets_criterion": bool(ret.mean() >= CRITERION and rollouts >= 4
                                    and steps >= env.MAX_STEPS),
            "criterion": f"mean return >= {CRITERION:g} over >= 4 rollouts of "
                         f"{env.MAX_STEPS} steps, flat ground"}


def _distance_reward(dx):
    """The forward shaping (env's) that a hull x change dx (m) earns."""
    return env.FORWARD_SHAPING * np.asarray(dx, np.float64) / walker.SCALE


def return_parts(ro) -> dict:
    """Where a recorded episode's return (``render.Rollout``, with its actions) comes from: the
    sum of its rewards is ``distance - torque + angle + fall``: the hull's forward shaping
    130 / SCALE * dx, the motors' cost TORQUE_COST * sum |a| (clipped to 1 per motor), the hull
    angle's shaping change and FALL_REWARD if it fell (a fall step pays only that, so distance and
    angle are read at the state before it). Also the steps taken, the mean of sum_j |a_j| per step
    (4 = every motor at full torque on every step) and the mean speed (m/s)."""
    taken = int(np.sum(~ro.done[:-1]))  # step i was taken if state i - 1 was not done
    fell = bool(taken and ro.done[taken] and ro.reward[taken] == env.FALL_REWARD)
    end = taken - 1 if fell else taken
    mag = np.clip(np.abs(np.asarray(ro.action[1:taken + 1], np.float64)), 0.0, 1.0).sum(-1)
    dx = float(ro.q[end, 0] - ro.q[0, 0])
    return {"steps": taken, "return": float(ro.ret[taken]),
            "distance": float(_distance_reward(dx)),
            "torque": float(env.TORQUE_COST * mag[:end].sum()),
            "angle": -env.ANGLE_SHAPING * float(abs(ro.q[end, 2]) - abs(ro.q[0, 2])),
            "fall": env.FALL_REWARD if fell else 0.0,
            "mean_action_magnitude": float(mag.mean()) if taken else 0.0,
            "speed_m_s": dx * walker.FPS / end if end else 0.0}


def box2d_check(weights: np.ndarray, seed: int = 0, rollouts: int = 4,
                steps: int = env.MAX_STEPS, legs=None) -> dict:
    """The same controller's episodes in gymnasium's Box2D walker on exactly flat ground, with
    body ``legs`` (8,) px (default gymnasium's; episode seeds seed + i, one process per episode up
    to the core count)."""
    from experiments import box2d_walker as b2

    tasks = b2.controller_tasks([weights] * rollouts, range(seed, seed + rollouts), "flat", steps,
                                legs=legs)
    eps = b2.episodes(tasks, processes=min(rollouts, b2.default_processes()))
    ret = np.asarray([e["ret"] for e in eps], np.float64)
    return {"episode_seeds": list(range(seed, seed + rollouts)), "returns": ret.tolist(),
            "mean_return": float(ret.mean()), "lengths": [int(e["length"]) for e in eps],
            "final_x": [float(e["final_x"]) for e in eps], "fell": [bool(e["fell"]) for e in eps]}


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("controller", type=Path, help=".npz holding the controller")
    ap.add_argument("--key", default=None, help="the controller's array name in the .npz "
                    "(default: a walker file's 'weights')")
    ap.add_argument("--legs", default=None, help="8 comma-separated leg sizes in px (default: the "
                    "walker file's legs, else the default body)")
    ap.add_argument("--out", type=Path, required=True, help="the walker .npz to write")
    ap.add_argument("--gif", type=Path, default=None, help="also draw the first episode here")
    ap.add_argument("--seed", type=int, default=1, help="PRNG seed of the episodes (default 1)")
    ap.add_argument("--rollouts", type=int, default=4)
    ap.add_argument("--steps", type=int, default=env.MAX_STEPS)
    ap.add_argument("--every", type=int, default=4, help="GIF: draw every N-th step")
    ap.add_argument("--box2d", action="store_true",
                    help="also play the controller, with its legs, in gymnasium's Box2D walker")
    a = ap.parse_args(argv)
    for name in ("rollouts", "steps", "every"):
        if getattr(a, name) < 1:
            ap.error(f"--{name} = {getattr(a, name)} is invalid: must be an int >= 1")
    if a.steps > env.MAX_STEPS:
        ap.error(f"--steps = {a.steps} is invalid: must be <= {env.MAX_STEPS}")
    if a.out.suffix != ".npz":
        ap.error(f"--out = {a.out} is invalid: must end in .npz")
    if a.legs is not None:
        try:
            a.legs = np.asarray([float(v) for v in a.legs.split(",")], np.float32)
        except ValueError:
            ap.error(f"--legs = {a.legs!r} is invalid: must be 8 comma-separated numbers")
    return a


def main(argv=None) -> dict:
    a = parse(argv)
    try:
        weights, legs = load_controller(a.controller, a.key)
        legs = a.legs if a.legs is not None else legs
        legs = np.asarray(morphology.DEFAULT_LEGS if legs is None else legs, np.float32)
        morphology.validate(legs)
    except ValueError as e:
        raise SystemExit(str(e))
    where = compile_cache.enable()  # a second check loads the episode program
    print(f"[walker] {a.rollouts} episodes of {a.steps} steps: compiling the episode program first "
          f"(20-60 s on a CPU, less from the cache {where})", flush=True)
    res = check(weights, legs, a.seed, a.rollouts, a.steps)
    if a.box2d:
        res["box2d"] = box2d_check(weights, a.seed, a.rollouts, a.steps, legs)
    first = jax.random.split(jax.random.PRNGKey(a.seed), a.rollouts)[0]  # check's episode 0
    ro = render.rollout_frames(first, weights, legs, terrain.flat(), a.steps, a.steps)
    res.update(source=str(a.controller), key=a.key, legs=legs.tolist(), episode0=return_parts(ro))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(a.out, weights=weights, legs=legs)
    write_json_atomic(a.out.with_suffix(".json"), res)
    if a.gif is not None:
        render.write_gif(ro, a.gif, a.every)
    print(f"[walker] {a.controller}[{a.key or 'weights'}]: returns "
          f"{', '.join(f'{r:.1f}' for r in res['returns'])} (mean {res['mean_return']:.1f}), "
          f"hull x {', '.join(f'{x:.1f}' for x in res['final_x'])} m; criterion "
          f"{'met' if res['meets_criterion'] else 'not met'} -> {a.out}")
    e = res["episode0"]
    print(f"[walker] episode 0: return {e['return']:.1f} = distance {e['distance']:.1f} - torque "
          f"{e['torque']:.1f} + angle {e['angle']:.1f} + fall {e['fall']:.0f}; sum |a| "
          f"{e['mean_action_magnitude']:.2f} of 4 per step, {e['speed_m_s']:.2f} m/s")
    if a.box2d:
        b = res["box2d"]
        print(f"[walker] in gymnasium's Box2D: returns {', '.join(f'{r:.1f}' for r in b['returns'])}"
              f" (mean {b['mean_return']:.1f}), hull x {', '.join(f'{x:.1f}' for x in b['final_x'])} m")
    return res


if __name__ == "__main__":
    main()
