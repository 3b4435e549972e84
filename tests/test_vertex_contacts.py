"""Terrain corners against the sides of the leg boxes (walker.candidates' terrain-corner contacts):
a shin coming down by its side onto a stump's top corners, a stair's nose or a pit's rim rests on
them, a walker pushed into a stump is stopped by it, and a leg thrown fast at a wall is stopped at
its face (the swept contacts: Box2D's continuous collision), on the full physics
step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import env, morphology, terrain, walker

LEGS = jnp.asarray(morphology.DEFAULT_LEGS)
G = float(terrain.TERRAIN_HEIGHT)
X = float(terrain.START_X)
STEP = jax.jit(env.step)  # one program for every case: the polylines have the same length


def _state(points, q=None, qd=None) -> env.WalkerState:
    """A default-body walker at rest on the polyline ``points`` [(x, z), ...] padded to
    terrain.NUM_POINTS; q / qd (7,) replace the start pose / velocity."""
    x = np.full(terrain.NUM_POINTS, points[-1][0], np.float32)
    z = np.full(terrain.NUM_POINTS, points[-1][1], np.float32)
    x[:len(points)], z[:len(points)] = np.array(points, np.float32).T
    s = env.init(jax.random.PRNGKey(0), LEGS, terrain.flat())
    s = s.replace(tx=jnp.asarray(x), ty=jnp.asarray(z), push=jnp.float32(0.0))
    ph = s.phys.replace(q=s.phys.q if q is None else q, qd=s.phys.qd if qd is None else qd)
    return s.replace(phys=ph)


def _corners(q) -> np.ndarray:
    """World (x, z) box corners (4 segments, 4, 2) of the default body at q."""
    x, _ = walker._kin(walker.body_system(LEGS), q, jnp.zeros(walker.NQ))
    return np.asarray(walker.box_corners(LEGS, x))


def _thrown_at_face(s, speed, face_x, top, steps):
    """Throw walker ``s`` forward at ``speed`` (m/s) at a face x = face_x below height ``top`` and
    step it with zero action: the final state and, per step, how far the leg box corners below
    the top (3 cm margin) reach past the face (m; -1 when none is that low)."""
    s = s.replace(phys=s.phys.replace(qd=s.phys.qd.at[0].set(speed)))
    past = []
    for _ in range(steps):
        s = STEP(s, jnp.zeros(4))
        c = _corners(s.phys.q).reshape(-1, 2)
        low = c[c[:, 1] < top - 0.03]
        past.append((low[:, 0] - face_x).max() if len(low) else -1.0)
    return s, past


TOP = G + 1.2  # the corner height of every case below
CASES = {  # polylines whose convex corners at height TOP lie under the folded shins
    "stump": [(0, G), (X - 0.8, G), (X - 0.8, TOP), (X - 0.333, TOP), (X - 0.333, G), (100, G)],
    "stair_nose": [(0, G), (X - 0.5, G), (X - 0.5, TOP), (100, TOP)],
    "pit_rim": [(0, TOP), (X - 0.5, TOP), (X - 0.5, G), (X + 3, G), (X + 3, TOP), (100, TOP)],
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_shin_lowered_by_its_side_onto_a_terrain_corner_rests_on_it(case):
    """Both shins folded back horizontal (knees -1.55 rad, thighs down), their lower sides 1 cm
    above the contact skin over the corner(s), nothing else near the ground, zero action: the
    corner catches the shins' side (no box corner of theirs is near any ground) and holds it at
    the skin for the rest of the 15 steps, never more than 5 mm inside; without terrain-corner
    contacts the shins would fall through it."""
    q = jnp.array([X, 0.0, 0.0, 0.0, -1.55, 0.0, -1.55])
    shin_low = _corners(q)[[1, 3]].reshape(-1, 2)[:, 1].min()
    q = q.at[1].set(TOP - shin_low + walker.CONTACT_SKIN + 0.01)
    s = _state(CASES[case], q)
    sys = walker.body_system(LEGS)
    gaps, pens = [], []
    for _ in range(15):
        s = STEP(s, jnp.zeros(4))
        d = np.asarray(walker.leg_distances(sys, LEGS, s.tx, s.ty, s.phys.q))
        gaps.append(d[walker.VERTEX_CANDS].min() - walker.CONTACT_SKIN)
        pens.append(d[walker.CORNER_CANDS].min() - walker.CONTACT_SKIN)
    gaps = np.array(gaps)
    assert not bool(s.done) and float(s.max_vpen) < 0.005, (case, float(s.max_vpen))
    landed = int(np.argmax(gaps < 0.0))
    assert gaps[landed] < 0.0 and landed < 8, (case, gaps)  # it touches within 8 steps ...
    assert np.all(np.abs(gaps[landed:]) < 0.005), (case, gaps)  # ... and stays at the skin
    if case == "stump":  # across a stump nothing but its top corners can carry the shins
        assert min(pens) > 0.02, pens


def test_a_walker_pushed_into_a_stump_is_stopped_by_it():
    """The default walker standing 0.5 m before a 0.7 m stump, thrown at it at 2 m/s: no leg box
    corner below the stump's top gets past its face, and no terrain corner gets more than 3 cm into
    a leg (the walker tips over the stump instead)."""
    sx, top = X + 0.5, G + 0.7
    s = _state([(0, G), (sx, G), (sx, top), (sx + 0.467, top), (sx + 0.467, G), (100, G)])
    s, past = _thrown_at_face(s, 2.0, sx, top, 40)
    assert max(past) < 0.0, past
    assert float(s.phys.q[0]) > sx - 0.2  # the hull did move on towards and over it
    assert float(s.max_pen) < 0.03 and float(s.max_vpen) < 0.03


def test_a_leg_thrown_fast_at_a_wall_is_stopped_at_its_face():
    """The default walker 4 cm above a tread, a 1.5 m wall 5 cm ahead of its front foot, thrown
    at it at 8 m/s (8 cm per 10 ms substep). The front foot's nearest feature is the tread, so
    only the swept contacts see the wall coming at it: no leg box corner gets more than 1 cm into
    the terrain (2.2 cm without them) and none below the wall's top passes its face."""
    q = jnp.array([X, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    c = _corners(q).reshape(-1, 2)
    q = q.at[1].set(G - c[:, 1].min() + walker.CONTACT_SKIN + 0.02)
    rx, top = float(c[:, 0].max()) + walker.CONTACT_SKIN + 0.05, G + 1.5
    s = _state([(0, G), (rx, G), (rx, top), (100, top)], q)
    s, past = _thrown_at_face(s, 8.0, rx, top, 6)
    assert not bool(s.done)
    assert max(past) < 0.0, past
    assert float(s.max_pen) < 0.01, float(s.max_pen)
