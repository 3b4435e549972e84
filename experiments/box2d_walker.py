"""The reference side of the parity and learning programs: gymnasium's Box2D BipedalWalker in numpy.

No JAX here, so worker processes (one per core, ``multiprocessing`` spawn) start fast.

* ``ParityWalker(flat=...)``: gymnasium's ``BipedalWalker`` (non-hardcore) with two additions:
  ``flat=True`` replaces the terrain generator by exactly flat ground at ``TERRAIN_HEIGHT`` (the
  same 200 grid points and edge fixtures as gymnasium's, every height equal; ``flat=False`` is
  gymnasium's own roughness-1 grass); and the reset push is known and settable: ``env.push`` is the
  horizontal force (N) gymnasium applied to the hull in the reset step, and
  ``reset(seed=..., options={"push": f})`` makes it ``f`` instead (Box2D sums forces until the
  world step, so a correcting force is added before the reset step). ``terrain_x`` / ``terrain_y``
  (200,) are gymnasium's ground polyline.
* ``policy_apply(weights (2720,), obs (24,))``: poetjax's 24-40-40-4 controller (``poetjax.policy``:
  no biases, identity activations, row-major (24,40), (40,40), (40,4) blocks) in float32 numpy.
* ``episode(...)``: one episode capped at ``max_steps`` policy steps (1000), from a controller or a
  fixed action sequence; returns return, length, fell, finished, final x and, on request, the hull
  trajectory (x, y, angle, ground height under the hull) per step.
* ``episodes(tasks, processes)``: many episodes in a process pool (one process per core).
"""

from __future__ import annotations

import copy
import multiprocessing
import os
from typing import Iterable, Sequence

import numpy as np
from gymnasium.envs.box2d import bipedal_walker as bw

from poetjax.layout import ACT_DIM, HIDDEN, NUM_WEIGHTS, OBS_DIM, SHAPES  # noqa: F401 (no JAX)
from poetjax import layout
MAX_STEPS = 1000
TERRAINS = ("flat", "grass")
FINISH_X = (bw.TERRAIN_LENGTH - bw.TERRAIN_GRASS) * bw.TERRAIN_STEP


def unflatten(weights: np.ndarray) -> tuple[np.ndarray, ...]:
    """Flat weights (2720,) -> float32 matrices (24,40), (40,40), (40,4) (poetjax's layout)."""
    w = np.asarray(weights, np.float32)
    if w.shape != (NUM_WEIGHTS,):
        raise ValueError(f"weights: shape {w.shape} is invalid: must be ({NUM_WEIGHTS},)")
    return layout.unflatten(w)


def policy_apply(weights: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Action (4,) float32 for observation (24,) (or a batch (..., 24)): obs @ W1 @ W2 @ W3."""
    h = np.asarray(obs, np.float32)
    for m in unflatten(weights):
        h = h @ m
    return h


class ParityWalker(bw.BipedalWalker):
    """gymnasium's BipedalWalker (non-hardcore) with optional exactly-flat ground, a known,
    settable reset push (see the module docstring) and optional leg sizes ``legs`` (8,) px in
    poetjax's order (left upper w, h, left lower w, h, then the right leg; left is gymnasium's
    first leg): boxes of those sizes, spawned as gymnasium spawns its own (the hull at the ground
    plus the longer leg's length, each segment where gymnasium puts a segment of its size). The
    default sizes give gymnasium's walker exactly (``tests/test_box2d_legs.py``)."""

    def __init__(self, flat: bool = True, legs=None):
        super().__init__(render_mode=None, hardcore=False)
        self.flat = bool(flat)
        self.push = 0.0
        self._forced_push: float | None = None
        self._correction: float | None = None
        self.legs_px = None if legs is None else _checked_legs(legs)
        self._rebuild = False

    def _generate_terrain(self, hardcore):
        if not self.flat:
            return super()._generate_terrain(hardcore)
        self.terrain = []
        self.terrain_x = [i * bw.TERRAIN_STEP for i in range(bw.TERRAIN_LENGTH)]
        self.terrain_y = [bw.TERRAIN_HEIGHT] * bw.TERRAIN_LENGTH
        self.terrain_poly = []
        for i in range(bw.TERRAIN_LENGTH - 1):
            poly = [(self.terrain_x[i], self.terrain_y[i]),
                    (self.terrain_x[i + 1], self.terrain_y[i + 1])]
            self.fd_edge.shape.vertices = poly
            t = self.world.CreateStaticBody(fixtures=self.fd_edge)
            t.color1 = t.color2 = (76, 255 if i % 2 == 0 else 204, 76)
            self.terrain.append(t)
            self.terrain_poly.append((poly + [(poly[1][0], 0), (poly[0][0], 0)], (102, 153, 76)))
        self.terrain.reverse()

    def _generate_clouds(self):
        super()._generate_clouds()
        # gymnasium draws the push right after the clouds: read it from a copy of the generator
        drawn = float(copy.deepcopy(self.np_random).uniform(-bw.INITIAL_RANDOM, bw.INITIAL_RANDOM))
        if self._forced_push is None:
            self.push, self._correction = drawn, None
        else:
            self.push, self._correction = self._forced_push, self._forced_push - drawn

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        push = None if not options else options.get("push")
        if push is not None and not (np.isfinite(push) and abs(push) <= 1e3):
            raise ValueError(f"options['push'] = {push!r} is invalid: must be a finite force in "
                             f"[-1000, 1000] N")
        self._forced_push = None if push is None else float(push)
        self._rebuild = self.legs_px is not None
        return super().reset(seed=seed, options=options)

    def step(self, action):
        if self._rebuild:  # the reset step, before any physics: this body's legs for gymnasium's
            self._rebuild = False
            _rebuild_legs(self, self.legs_px)
        if self._correction is not None:  # the reset step: make the summed push the forced one
            self.hull.ApplyForceToCenter((self._correction, 0.0), True)
            self._correction = None
        return super().step(action)

    def ground_height(self, x: float) -> float:
        """Ground height (m) at x on gymnasium's polyline."""
        return float(np.interp(x, self.terrain_x, self.terrain_y))

    def hull_pose(self) -> tuple[float, float, float, float]:
        """(hull x, hull y, hull angle, ground height under the hull), metres / radians."""
        p = self.hull.position
        return float(p.x), float(p.y), float(self.hull.angle), self.ground_height(float(p.x))


def _checked_legs(legs) -> tuple[float, ...]:
    """Leg sizes (8,) px as floats; ValueError naming the shape or the value otherwise (the bounds
    are poetjax's to check: ``morphology.validate``)."""
    a = np.asarray(legs, np.float64)
    if a.shape != (8,) or not np.all(np.isfinite(a)) or not np.all(a > 0):
        raise ValueError(f"legs = {np.asarray(legs).tolist()} is invalid: must be 8 finite sizes "
                         f"> 0 (px)")
    return tuple(float(v) for v in a)


def _segment_sizes(legs_px) -> np.ndarray:
    """Leg sizes (8,) px -> (leg, segment, (w, h)) in metres, (2, 2, 2): left then right leg,
    upper then lower segment."""
    return np.asarray(legs_px, np.float64).reshape(2, 2, 2) / bw.SCALE


def _rebuild_legs(env: ParityWalker, legs_px) -> None:
    """Replace a just-reset walker's four leg bodies and joints by boxes of ``legs_px`` (px), in
    gymnasium's order and with its fixtures, joints and limits; the hull moves to the ground height
    plus the longer leg (gymnasium: plus 2 LEG_H)."""
    for j in env.joints:
        env.world.DestroyJoint(j)
    for b in env.legs:
        env.world.DestroyBody(b)
    size = _segment_sizes(legs_px)
    x0 = float(env.hull.position.x)
    y0 = bw.TERRAIN_HEIGHT + float(size[:, :, 1].sum(axis=1).max())
    env.hull.position = (x0, y0)
    env.legs, env.joints = [], []
    for k, i in enumerate((-1, 1)):
        (wu, hu), (wl, hl) = size[k]
        upper = env.world.CreateDynamicBody(
            position=(x0, y0 - hu / 2 - bw.LEG_DOWN), angle=i * 0.05,
            fixtures=_leg_fixture(wu, hu))
        env.joints.append(env.world.CreateJoint(bw.revoluteJointDef(
            bodyA=env.hull, bodyB=upper, localAnchorA=(0, bw.LEG_DOWN), localAnchorB=(0, hu / 2),
            enableMotor=True, enableLimit=True, maxMotorTorque=bw.MOTORS_TORQUE, motorSpeed=i,
            lowerAngle=-0.8, upperAngle=1.1)))
        lower = env.world.CreateDynamicBody(
            position=(x0, y0 - hu - hl / 2 - bw.LEG_DOWN), angle=i * 0.05,
            fixtures=_leg_fixture(wl, hl))
        env.joints.append(env.world.CreateJoint(bw.revoluteJointDef(
            bodyA=upper, bodyB=lower, localAnchorA=(0, -hu / 2), localAnchorB=(0, hl / 2),
            enableMotor=True, enableLimit=True, maxMotorTorque=bw.MOTORS_TORQUE, motorSpeed=1,
            lowerAngle=-1.6, upperAngle=-0.1)))
        for b in (upper, lower):  # gymnasium's leg colours
            b.color1 = (153 - i * 25, 76 - i * 25, 127 - i * 25)
            b.color2 = (102 - i * 25, 51 - i * 25, 76 - i * 25)
        lower.ground_contact = False
        env.legs += [upper, lower]
    env.drawlist = env.terrain + env.legs + [env.hull]


def _leg_fixture(w: float, h: float):
    """gymnasium's leg fixture (``LEG_FD``: density 1, no restitution, colliding with the ground
    only) as a box w x h (m)."""
    return bw.fixtureDef(shape=bw.polygonShape(box=(w / 2, h / 2)), density=1.0, restitution=0.0,
                         categoryBits=0x0020, maskBits=0x001)


def assemble(env: ParityWalker, clearance: float) -> None:
    """Re-pose a reset walker as poetjax starts: every joint satisfied at angle 0 (thighs and shins
    at Box2D's +-0.05 rad leg angles, knees straight), at rest, the hull level at its x and
    ``clearance`` (m) above the height at which the lowest box corner touches the ground line.
    gymnasium's own spawn is dislocated (docs/design.md): its reset step folds the knees to -0.88.
    A walker with ``legs`` is posed with its own segment sizes."""
    hull = env.hull
    x0 = float(hull.position.x)
    if env.legs_px is None:  # gymnasium's constants, as the parity figures were measured with
        seg = [((bw.LEG_H / 2, bw.LEG_H * 1.5), 2 * bw.LEG_H, bw.LEG_W * 0.8 / 2)] * 2
    else:  # per leg: (upper, lower) centres down the leg, its length, the lower half-width
        seg = [((hu / 2, hu + hl / 2), hu + hl, wl / 2)
               for (_, hu), (wl, hl) in _segment_sizes(env.legs_px)]
    deepest = 0.0
    for (_, length, half_w), i in zip(seg, (-1, 1)):  # the lowest corner below the hull origin
        c, s = np.cos(0.05 * i), abs(np.sin(0.05 * i))  # of a straight leg at angle 0.05 i
        deepest = max(deepest, -bw.LEG_DOWN + length * c + half_w * s)
    y0 = bw.TERRAIN_HEIGHT + deepest + clearance
    hull.position, hull.angle = (x0, y0), 0.0
    hip = np.array([x0, y0 + bw.LEG_DOWN])
    for k, i in enumerate((-1, 1)):
        a = 0.05 * i
        axis = np.array([np.sin(a), -np.cos(a)])  # down the leg
        upper, lower = env.legs[2 * k], env.legs[2 * k + 1]
        (cu, cl), _, _ = seg[k]
        upper.position, lower.position = tuple(hip + axis * cu), tuple(hip + axis * cl)
        upper.angle = lower.angle = a
    for b in [hull] + env.legs:
        b.linearVelocity, b.angularVelocity, b.awake = (0.0, 0.0), 0.0, True


def _check_terrain(terrain: str) -> None:
    if terrain not in TERRAINS:
        raise ValueError(f"terrain = {terrain!r} is invalid: must be one of {TERRAINS}")


def terrain_and_push(seed: int, terrain: str) -> dict:
    """gymnasium's ground (terrain_y (200,) float64; x is i * TERRAIN_STEP) and reset push (N) of
    the episode with this seed; the poetjax side of the parity harness replays both."""
    _check_terrain(terrain)
    env = ParityWalker(flat=terrain == "flat")
    env.reset(seed=int(seed))
    out = {"terrain_y": np.asarray(env.terrain_y, np.float64), "push": env.push}
    env.close()
    return out


def episode(seed: int, terrain: str = "flat", weights: np.ndarray | None = None,
            actions: np.ndarray | None = None, controller=None, push: float | None = None,
            max_steps: int = MAX_STEPS, trajectory: bool = False, env: ParityWalker | None = None,
            legs=None, assembled: float | None = None) -> dict:
    """One episode on ``terrain`` ("flat" or "grass") with gymnasium's seed ``seed``.

    Exactly one of ``weights`` (2720,) (the network acts on each observation), ``actions`` (T, 4)
    (played in order; the episode stops after T steps or at ``max_steps``) or ``controller`` (a
    function obs (24,) -> action (4,)) is given. ``push``
    overrides the reset push (N); ``legs`` (8,) px a body other than gymnasium's (``ParityWalker``).
    ``assembled`` (a clearance, m) starts the walker as poetjax does instead of from gymnasium's
    dislocated spawn: after gymnasium's reset, ``assemble`` re-poses it, the push is applied again
    and one zero-action step (not counted, as poetjax's reset step) gives the first observation.
    Returns ret, length (policy steps), fell (hull touched the ground
    or x < 0: the -100 ending), finished (passed the flag), final_x, push; with ``trajectory``
    also ``pose`` (length + 1, 4): hull x, y, angle, ground height under the hull after the reset
    step and after every step.

    Each episode gets a fresh environment unless ``env`` is given: a reused Box2D world keeps its
    broad-phase history, and the same seed and actions then give a different episode (measured:
    a 200-step gait that falls at step 41 in a fresh world walked 200 steps in a reused one).
    """
    _check_terrain(terrain)
    if sum(x is not None for x in (weights, actions, controller)) != 1:
        raise ValueError("episode: give exactly one of weights, actions or controller")
    if not isinstance(max_steps, (int, np.integer)) or max_steps < 0:
        raise ValueError(f"max_steps = {max_steps!r} is invalid: must be an int >= 0")
    mats = None if weights is None else unflatten(weights)
    acts = None if actions is None else np.asarray(actions, np.float32).reshape(-1, ACT_DIM)
    horizon = max_steps if acts is None else min(max_steps, len(acts))
    own = env is None
    if own:
        env = ParityWalker(flat=terrain == "flat", legs=legs)
    elif env.flat != (terrain == "flat"):
        raise ValueError(f"env: flat={env.flat} does not match terrain = {terrain!r}")
    elif legs is not None and env.legs_px != _checked_legs(legs):
        raise ValueError(f"env: legs {env.legs_px} do not match legs = {list(legs)}")
    obs, _ = env.reset(seed=int(seed), options=None if push is None else {"push": push})
    if assembled is not None:
        assemble(env, float(assembled))
        env.hull.ApplyForceToCenter((env.push, 0.0), True)
        obs = env.step(np.zeros(ACT_DIM, np.float32))[0]
    poses = [env.hull_pose()] if trajectory else None
    ret, length, fell, finished = 0.0, 0, False, False
    while length < horizon:
        if controller is not None:
            a = np.asarray(controller(obs), np.float32)
        elif mats is None:
            a = acts[length]
        else:
            a = np.asarray(obs, np.float32)
            for m in mats:
                a = a @ m
        obs, r, terminated, _, _ = env.step(a)
        ret += float(r)
        length += 1
        if trajectory:
            poses.append(env.hull_pose())
        if terminated:
            fell = bool(env.game_over or env.hull.position.x < 0)
            finished = not fell
            break
    out = {"ret": ret, "length": length, "fell": fell, "finished": finished,
           "final_x": float(env.hull.position.x), "push": env.push}
    if trajectory:
        out["pose"] = np.asarray(poses, np.float64)
    if own:
        env.close()
    return out


# ---- a process pool of episodes ------------------------------------------------------------------

def _task(args: dict) -> dict:
    return episode(**args)


def default_processes() -> int:
    """One worker process per core."""
    return max(1, os.cpu_count() or 1)


def episodes(tasks: Sequence[dict], processes: int | None = None, pool=None) -> list[dict]:
    """Run ``episode(**task)`` for every task (dicts of its keyword arguments), in order, in a
    spawn-context process pool of ``processes`` workers (default one per core; 1 runs in this
    process). A caller running many batches passes its own ``pool`` (see ``make_pool``)."""
    tasks = list(tasks)
    if pool is not None:
        return pool.map(_task, tasks, chunksize=max(1, len(tasks) // (8 * default_processes())))
    n = default_processes() if processes is None else int(processes)
    if n < 1:
        raise ValueError(f"processes = {processes!r} is invalid: must be an int >= 1")
    if n == 1 or len(tasks) <= 1:
        return [_task(t) for t in tasks]
    with make_pool(n) as p:
        return episodes(tasks, pool=p)


def make_pool(processes: int | None = None):
    """A spawn-context pool (fork is unsafe once JAX's threads run in the parent)."""
    n = default_processes() if processes is None else int(processes)
    return multiprocessing.get_context("spawn").Pool(n)


def controller_tasks(weights: Iterable[np.ndarray], seeds: Iterable[int], terrain: str,
                     max_steps: int = MAX_STEPS, legs=None, assembled: float | None = None
                     ) -> list[dict]:
    """Tasks for ``episodes``: controller i on gymnasium's episode seed i (with body ``legs`` (8,)
    px, default gymnasium's; ``assembled``: poetjax's start, see ``episode``)."""
    body = None if legs is None else _checked_legs(legs)
    return [{"seed": int(s), "terrain": terrain, "weights": np.asarray(w, np.float32),
             "max_steps": int(max_steps), "legs": body, "assembled": assembled}
            for w, s in zip(weights, seeds)]
