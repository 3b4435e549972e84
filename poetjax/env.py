"""The bipedal-walker episode: reset / step / observation / reward / termination (docs/spec.md §2).

gymnax-style and pure: ``reset(key, legs, env_params)`` builds a fresh terrain and body and takes
the zero-action first step (with the random push); ``step(state, action)`` advances one 20 ms env
step (``walker.SUBSTEPS`` physics substeps of 10 ms). The level (terrain parameters + legs) is
data, never structure.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from poetjax import contacts, terrain, walker
from poetjax.walker import Physics

MAX_STEPS = 1000
LIDAR_RANGE = 160.0 / walker.SCALE
LIDAR_DIRS = np.stack([np.sin(0.15 * np.arange(10)), -np.cos(0.15 * np.arange(10))], -1).astype(
    np.float32)
PUSH_FORCE = 5.0  # N: U(-5, 5) horizontal force on the hull during the first step
FALL_REWARD = -100.0
FORWARD_SHAPING = 130.0  # the hull x shaping: FORWARD_SHAPING / SCALE per metre (130 / 30)
ANGLE_SHAPING = 5.0  # shaping lost per radian of hull angle
TORQUE_COST = 0.00035 * walker.MOTOR_TORQUE
CONTACT_MARGIN = 0.001  # a lower leg touches within 1 mm of the contact skin (Box2D: inside it; the
# speculative rows land corners exactly on the skin, so the flag needs a margin against round-off)
# the knees start at 0, outside [-1.6, -0.1]; limit overshoot counts from this step on
LIMIT_GRACE = 5
# a generalised speed past this (m/s, rad/s) is a solver blow-up, treated as non-finite physics:
# the fastest real ones seen are a light shin's impacts, ~26 rad/s (docs/design.md, "Non-finite")
MAX_SPEED = 200.0
VIEW_W, VIEW_H = 600.0 / walker.SCALE, 400.0 / walker.SCALE


@flax.struct.dataclass
class WalkerState:
    """One episode's state. Shapes: obs (24,), legs (8,), tx/ty (N,) terrain polyline; scalars:
    reward/ret/shaping/max_pen/max_vpen/max_limit/push float32, t int32,
    done/fell/finished/nonfinite/started bool."""

    phys: Physics
    tx: jax.Array
    ty: jax.Array
    legs: jax.Array
    obs: jax.Array
    reward: jax.Array
    ret: jax.Array
    shaping: jax.Array
    done: jax.Array
    fell: jax.Array
    finished: jax.Array
    nonfinite: jax.Array
    t: jax.Array
    max_pen: jax.Array  # deepest leg-box corner in the ground (m, past the skin) before any fall
    max_vpen: jax.Array  # deepest terrain corner in a leg box (m, past the skin) before any fall
    max_limit: jax.Array  # largest joint-limit overshoot (rad) before any fall, from LIMIT_GRACE on
    push: jax.Array  # hull x force (N) of the reset step
    started: jax.Array  # False until the reset step has been taken

    @property
    def hull_pos(self) -> jax.Array:
        """Hull origin (x, z) in metres (2,)."""
        return self.phys.q[:2]


def _shaping(q):
    return FORWARD_SHAPING * q[0] / walker.SCALE - ANGLE_SHAPING * jnp.abs(q[2])


def _observe(st: WalkerState, touch: jax.Array) -> jax.Array:
    q, qd = st.phys.q, st.phys.qd
    # Box2D reports the hull's centre-of-mass velocity
    c, s = jnp.cos(q[2]), jnp.sin(q[2])
    r = jnp.array([[c, -s], [s, c]]) @ jnp.asarray(walker.HULL_COM, jnp.float32)
    v = qd[:2] + qd[2] * jnp.array([-r[1], r[0]])
    lidar = contacts.raycast(st.tx, st.ty, q[:2], jnp.asarray(LIDAR_DIRS), LIDAR_RANGE)
    leg = lambda hip, knee, contact: jnp.stack([
        q[hip], qd[hip] / walker.SPEED_HIP, q[knee] + 1.0, qd[knee] / walker.SPEED_KNEE,
        contact.astype(jnp.float32)])
    return jnp.concatenate([
        jnp.stack([q[2], 2.0 * qd[2] / walker.FPS, 0.3 * v[0] * VIEW_W / walker.FPS,
                   0.3 * v[1] * VIEW_H / walker.FPS]),
        leg(3, 4, touch[0]), leg(5, 6, touch[1]), lidar])


def _physics(st: WalkerState, target, cap, push):
    """Run the substeps; returns new Physics and each contact candidate's smallest ground
    distance over the step (NUM_CAND,), the end of the last substep included (linearised)."""
    sys = walker.body_system(st.legs)

    def body(ph, _):
        return walker.substep(sys, st.legs, st.tx, st.ty, ph, target, cap, push)

    ph, dists = jax.lax.scan(body, st.phys, None, length=walker.SUBSTEPS)
    return ph, dists.min(0)


def _advance(st: WalkerState, action: jax.Array, max_steps: int) -> WalkerState:
    """One 20 ms step. The first step of an episode (``started`` False) is the reset step: zero
    action, the stored push, reward 0, no time counted."""
    first = ~st.started
    a = jnp.where(first, 0.0, jnp.asarray(action, jnp.float32))
    mag = jnp.clip(jnp.abs(a), 0.0, 1.0)
    target = jnp.asarray(walker.MOTOR_SPEED) * jnp.sign(a)
    cap = walker.MOTOR_TORQUE * mag
    ph, dmin = _physics(st, target, cap, jnp.where(first, st.push, 0.0))
    finite = jnp.all(jnp.isfinite(ph.q)) & jnp.all(jnp.isfinite(ph.qd)) & jnp.all(
        jnp.isfinite(ph.lam)) & jnp.all(jnp.abs(ph.qd) < MAX_SPEED)
    ph = jax.tree.map(lambda new, old: jnp.where(finite, new, old), ph, st.phys)
    touch = jnp.min(dmin[jnp.asarray(walker.SHIN_CANDS)], -1) < CONTACT_MARGIN  # (2,) shins
    nxt = st.replace(phys=ph, t=st.t + jnp.where(first, 0, 1).astype(jnp.int32),
                     started=jnp.ones((), bool))
    obs = _observe(nxt, touch)
    q = ph.q
    hull_hit = contacts.polygon_hits_ground(st.tx, st.ty, walker.hull_polygon(q),
                                           margin=walker.CONTACT_SKIN)  # Box2D: within the skins
    fell = (hull_hit | (q[0] < 0.0)) & ~first | ~finite
    finished = (q[0] > terrain.FINISH_X) & ~first
    shaping = _shaping(q)
    reward = shaping - st.shaping - TORQUE_COST * mag.sum()
    reward = jnp.where(fell, FALL_REWARD, reward)
    reward = jnp.where(first, 0.0, reward)
    done = fell | finished | (nxt.t >= max_steps)
    deep = lambda cands, old: jnp.where(fell, old, jnp.maximum(old, -jnp.min(dmin[cands])))
    pen = deep(jnp.asarray(walker.CORNER_CANDS), st.max_pen)
    vpen = deep(jnp.asarray(walker.VERTEX_CANDS), st.max_vpen)
    qh = q[walker.HINGE_DOFS]
    over = jnp.max(jnp.maximum(qh - walker.LIMIT_HI, walker.LIMIT_LO - qh))
    lim = jnp.where(fell | (nxt.t < LIMIT_GRACE), st.max_limit, jnp.maximum(st.max_limit, over))
    return nxt.replace(obs=obs, reward=reward, ret=st.ret + reward, shaping=shaping, done=done,
                       fell=fell, finished=finished, nonfinite=st.nonfinite | ~finite,
                       max_pen=pen, max_vpen=vpen, max_limit=lim)


def init(key: jax.Array, legs: jax.Array, env_params: terrain.EnvParams) -> WalkerState:
    """A fresh episode before its reset step: new terrain from env_params, the body legs (8,) px
    standing at the start, the random push stored for the first step. ``reset`` = init + that step;
    batched rollouts take the reset step inside their loop so the physics is compiled once."""
    k_terrain, k_push = jax.random.split(key)
    tr = terrain.generate(k_terrain, env_params)
    legs = jnp.asarray(legs, jnp.float32)
    q0 = walker.initial_q(legs, jnp.float32(terrain.TERRAIN_HEIGHT), terrain.START_X)
    phys = Physics(q=q0, qd=jnp.zeros(walker.NQ), lam=jnp.zeros(walker.NUM_LAM))
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    no = jnp.zeros((), bool)
    return WalkerState(
        phys=phys, tx=tr.x, ty=tr.y, legs=legs, obs=jnp.zeros(24), reward=f32(0.0),
        ret=f32(0.0), shaping=_shaping(q0), done=no, fell=no, finished=no, nonfinite=no,
        t=jnp.int32(0), max_pen=f32(0.0), max_vpen=f32(0.0), max_limit=f32(0.0),
        push=jax.random.uniform(k_push, (), jnp.float32, -PUSH_FORCE, PUSH_FORCE), started=no)


def reset(key: jax.Array, legs: jax.Array, env_params: terrain.EnvParams) -> WalkerState:
    """A fresh episode: new terrain from env_params, the body legs (8,) px, the random push, and
    the first zero-action step (its observation is the first observation; reward 0)."""
    return _advance(init(key, legs, env_params), jnp.zeros(4), MAX_STEPS)


def step(state: WalkerState, action: jax.Array, max_steps: int = MAX_STEPS) -> WalkerState:
    """One env step with raw (unsquashed) action (4,); a done state is returned unchanged. On a
    state from ``init`` this is the reset step (action ignored)."""
    nxt = _advance(state, action, max_steps)
    return jax.tree.map(lambda o, n: jnp.where(state.done, o, n), state, nxt)
