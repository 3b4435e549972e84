"""Body as data, contact geometry and the small solvers: exact checks, no long rollouts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import constraints, contacts, morphology, solver, terrain, walker
from poetjax.morphology import DEFAULT_LEGS, SCALE


def test_default_body_has_reference_masses():
    sys = walker.template()
    m = np.asarray(sys.link.inertia.mass)
    np.testing.assert_allclose(m[0], 976 / 900 * 5, rtol=1e-5)  # hull polygon area x density 5
    np.testing.assert_allclose(m[0], 5.42, atol=0.005)
    np.testing.assert_allclose(m[[1, 3]], 8 * 34 / 900, rtol=1e-5)  # upper legs 0.302 kg
    np.testing.assert_allclose(m[[2, 4]], 6.4 * 34 / 900, rtol=1e-5)  # lower legs 0.242 kg
    assert sys.link_types == "31111" and sys.qd_size() == walker.NQ


def test_with_morphology_sets_geometry_masses_offsets():
    legs = morphology.sample(jax.random.PRNGKey(0), 6)
    batched = jax.jit(jax.vmap(walker.with_morphology, (None, 0)))(walker.template(), legs)
    legs = np.asarray(legs)
    w, h = legs[:, 0::2] / SCALE, legs[:, 1::2] / SCALE
    np.testing.assert_allclose(batched.link.inertia.mass[:, 1:], w * h, rtol=1e-5)
    np.testing.assert_allclose(batched.link.inertia.i[:, 1:, 1, 1], w * h * (w**2 + h**2) / 12,
                               rtol=1e-5)
    np.testing.assert_allclose(batched.link.inertia.transform.pos[:, 1:, 2], -h / 2, rtol=1e-6)
    # knees sit at the bottom of their thigh; hips at the fixed anchor below the hull
    np.testing.assert_allclose(batched.link.transform.pos[:, 2, 2], -h[:, 0], rtol=1e-6)
    np.testing.assert_allclose(batched.link.transform.pos[:, 4, 2], -h[:, 2], rtol=1e-6)
    np.testing.assert_allclose(batched.link.transform.pos[:, [1, 3], 2], -8 / 30, rtol=1e-6)
    np.testing.assert_allclose(batched.geom_size[:, 1:, 0], w / 2, rtol=1e-6)
    # the hull is untouched
    np.testing.assert_allclose(batched.link.inertia.mass[:, 0], walker.HULL_MASS, rtol=1e-6)
    assert np.all(np.isfinite(batched.dof.invweight)) and np.all(batched.dof.invweight > 0)


def test_with_morphology_of_default_legs_reproduces_mujoco_invweights():
    """MuJoCo's mj_setConst computed invweight0 for the parsed template; ours must agree."""
    sys = walker.template()
    new = jax.jit(walker.with_morphology)(sys, jnp.asarray(DEFAULT_LEGS))
    np.testing.assert_allclose(new.dof.invweight, sys.dof.invweight, rtol=1e-4)
    np.testing.assert_allclose(new.link.invweight, sys.link.invweight, rtol=1e-4)
    np.testing.assert_allclose(new.link.inertia.i, sys.link.inertia.i, rtol=1e-5, atol=1e-9)


def test_spd_inverse_matches_numpy():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(7, 7))
    m = a @ a.T + 0.1 * np.eye(7)
    np.testing.assert_allclose(solver.spd_inverse(jnp.asarray(m, jnp.float32)), np.linalg.inv(m),
                               rtol=2e-3, atol=2e-3)


def test_matvec_and_entries_match_numpy():
    """The step's unrolled matrix-vector product equals a float64 product to float32 round-off
    (also vmapped, where it replaces XLA's batched dot), and ``entries`` lists a[i, k]."""
    rng = np.random.default_rng(5)
    a = rng.normal(size=(3, 24, 7)).astype(np.float32)
    x = rng.normal(size=(3, 7)).astype(np.float32)
    want = np.einsum("bik,bk->bi", a.astype(np.float64), x)
    got = np.asarray(jax.jit(jax.vmap(solver.matvec))(a, x))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    lam = rng.normal(size=24).astype(np.float32)  # the transposed use: rows.T @ lam (NQ,)
    np.testing.assert_allclose(np.asarray(solver.matvec(jnp.asarray(a[1]).T, lam)),
                               a[1].astype(np.float64).T @ lam, rtol=1e-5, atol=1e-5)
    ent = solver.entries(jnp.asarray(a[0]))
    assert len(ent) == 24 and all(len(r) == 7 for r in ent)
    assert all(float(ent[i][k]) == a[0, i, k] for i in (0, 5, 23) for k in (0, 3, 6))


def test_pgs_solves_box_lcp():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(6, 6))
    A = a @ a.T + 6 * np.eye(6)
    b = rng.normal(size=6) * 3
    lo = np.array([0, 0, 0, -1.0, -0.5, 0])
    hi = np.array([np.inf, np.inf, np.inf, 1.0, 0.5, np.inf])
    active = np.array([1, 1, 1, 1, 1, 0], bool)
    x = np.asarray(solver.pgs(jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32),
                              jnp.asarray(lo), jnp.asarray(hi), jnp.zeros(6), jnp.asarray(active),
                              sweeps=200))
    w = A @ x + b
    assert x[5] == 0.0
    for i in range(5):
        assert lo[i] - 1e-6 <= x[i] <= hi[i] + 1e-6
        if lo[i] + 1e-4 < x[i] < hi[i] - 1e-4:
            assert abs(w[i]) < 1e-3  # interior: residual zero
        elif x[i] <= lo[i] + 1e-4:
            assert w[i] > -1e-3  # at the lower bound: pushing outward only
        else:
            assert w[i] < 1e-3


def _flat(n=40, z=1.0):
    tx = jnp.linspace(0.0, 10.0, n, dtype=jnp.float32)
    return tx, jnp.full(n, z, jnp.float32)


def test_sphere_contact_flat_and_wall():
    tx, ty = _flat()
    d, n, p = contacts.sphere_contact(tx, ty, jnp.array([3.0, 1.05]), jnp.float32(0.1))
    np.testing.assert_allclose(d, -0.05, atol=1e-5)
    np.testing.assert_allclose(n, [0.0, 1.0], atol=1e-5)
    np.testing.assert_allclose(p, [3.0, 0.95], atol=1e-5)
    # a pit: ground at 1 until x=5, wall down to 0, bottom, wall up at x=6
    tx = jnp.array([0, 5, 5, 6, 6, 10], jnp.float32)
    ty = jnp.array([1, 1, 0, 0, 1, 1], jnp.float32)
    tx = jnp.concatenate([tx, jnp.full(10, 10.0)])
    ty = jnp.concatenate([ty, jnp.ones(10)])
    d, n, _ = contacts.sphere_contact(tx, ty, jnp.array([5.95, 0.5]), jnp.float32(0.1))
    np.testing.assert_allclose(d, -0.05, atol=1e-5)  # 5 cm into the far wall
    np.testing.assert_allclose(n, [-1.0, 0.0], atol=1e-5)
    d, n, _ = contacts.sphere_contact(tx, ty, jnp.array([5.5, 0.5]), jnp.float32(0.1))
    np.testing.assert_allclose(d, 0.4, atol=1e-5)  # free inside the pit
    d, _, _ = contacts.sphere_contact(tx, ty, jnp.array([3.0, 0.5]), jnp.float32(0.1))
    assert d < -0.5  # deep inside the solid: signed distance is negative


def test_sphere_contact_sees_a_pit_wall_behind_a_run_of_repeated_points():
    """terrain.generate pads every grid slot to POINTS_PER_STEP points by repeating one: a pit's
    near wall is a slot (rim top, then its bottom three times). A point 1 cm past that wall, high
    in the pit, is 1 cm from the wall, not 0.5 m from the floor (the window once began inside the
    run and saw only the bottom's copies)."""
    pts = [(4.5, 1.0)] * 4 + [(5.0, 1.0)] + [(5.0, 0.0)] * 3 + [(5.5, 0.0)] * 4 + [(6.0, 0.0)] * 4
    tx, ty = (jnp.asarray(np.array(v, np.float32)) for v in zip(*pts))
    tx = jnp.concatenate([tx, jnp.full(16, 6.0)])
    ty = jnp.concatenate([ty, jnp.zeros(16)])
    d, n, _ = contacts.sphere_contact(tx, ty, jnp.array([5.01, 0.5]), jnp.float32(0.0))
    np.testing.assert_allclose(d, 0.01, atol=1e-5)
    np.testing.assert_allclose(n, [1.0, 0.0], atol=1e-5)
    d, n, _ = contacts.sphere_contact(tx, ty, jnp.array([4.99, 0.9]), jnp.float32(0.0))
    np.testing.assert_allclose(d, -0.01, atol=1e-5)  # inside the rim: out through the wall
    np.testing.assert_allclose(n, [1.0, 0.0], atol=1e-5)


def test_raycast_and_hull_overlap_analytic():
    tx, ty = _flat(200, 0.0)
    origin = jnp.array([2.0, 1.0])
    dirs = jnp.asarray(np.stack([np.sin(0.15 * np.arange(10)), -np.cos(0.15 * np.arange(10))], -1),
                       jnp.float32)
    frac = contacts.raycast(tx, ty, origin, dirs, 2.0)
    expect = np.minimum(1.0 / np.cos(0.15 * np.arange(10)) / 2.0, 1.0)
    np.testing.assert_allclose(frac, expect, atol=1e-5)
    hull = jnp.asarray(walker.HULL_POLY)
    assert not contacts.polygon_hits_ground(tx, ty, hull + jnp.array([2.0, 0.3]))
    assert contacts.polygon_hits_ground(tx, ty, hull + jnp.array([2.0, 0.2]))
    # a stump corner poking into the hull from below, with every hull vertex above ground
    sx = jnp.array([0, 2, 2, 2.5, 2.5, 10] + [10] * 10, jnp.float32)
    sy = jnp.array([0, 0, 0.5, 0.5, 0, 0] + [0] * 10, jnp.float32)
    assert contacts.polygon_hits_ground(sx, sy, hull + jnp.array([2.2, 0.6]))
    assert not contacts.polygon_hits_ground(sx, sy, hull + jnp.array([2.2, 0.8]))
    # with Box2D's skins (margin): the lowest hull vertex 3.3 cm above flat ground / the stump top
    for gx, gy, off in ((tx, ty, [2.0, 0.3]), (sx, sy, [2.2, 0.8])):
        assert contacts.polygon_hits_ground(gx, gy, hull + jnp.array(off), margin=0.04)
        assert not contacts.polygon_hits_ground(gx, gy, hull + jnp.array(off), margin=0.03)


def test_initial_pose_puts_the_lowest_foot_just_above_ground():
    legs = jnp.asarray(morphology.HIGH).at[3].set(20.0)  # left lower leg shorter
    q = walker.initial_q(legs, jnp.float32(3.0), 4.0)
    tx, ty = _flat(200, 3.0)
    d = walker.leg_distances(walker.body_system(legs), legs, tx, ty, q)
    np.testing.assert_allclose(jnp.min(d), walker.CONTACT_SKIN + 0.01, atol=1e-5)  # 1 cm off the skin
    assert np.all(np.asarray(d) > 0)


def _corner_bodies() -> np.ndarray:
    """Bodies at the corners of the morphology bounds: all 16 symmetric (thigh w, thigh h, shin w,
    shin h) low/high combinations, then 16 asymmetric corners drawn with a fixed key."""
    lo, hi = np.asarray(morphology.LOW), np.asarray(morphology.HIGH)
    sym = [np.where(np.tile(np.array(bits, bool), 2), hi, lo)
           for bits in np.ndindex(2, 2, 2, 2)]
    bits = np.asarray(jax.random.bernoulli(jax.random.PRNGKey(3), 0.5, (16, 8)))
    return np.concatenate([np.stack(sym), np.where(bits, hi, lo)]).astype(np.float32)


@pytest.mark.parametrize("legs", [DEFAULT_LEGS, morphology.LOW, morphology.HIGH,
                                  np.array([14.0, 8.5, 11.2, 8.5] * 2, np.float32)])
def test_boxes_are_the_segments_w_by_h_and_the_start_pose_is_flat_footed(legs):
    """Each segment collides as its Box2D box: the corners span w x h, and at the start pose (legs
    at Box2D's +-0.05 rad reference splay) a bottom corner of a shin is the lowest point, 1 cm above
    the contact skin (the widest and shortest segments included: no end sphere reaches past a
    segment's end), each shin's two bottom corners w sin(0.05) apart in height."""
    legs = jnp.asarray(legs)
    q = walker.initial_q(legs, jnp.float32(1.0), 3.0)
    x, _ = walker._kin(walker.body_system(legs), q, jnp.zeros(walker.NQ))
    c = np.asarray(walker.box_corners(legs, x))  # (4 segments, 4 corners, 2)
    w, h = np.asarray(legs)[0::2] / SCALE, np.asarray(legs)[1::2] / SCALE
    np.testing.assert_allclose(np.linalg.norm(c[:, 1] - c[:, 0], axis=-1), w, rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(c[:, 2] - c[:, 0], axis=-1), h, rtol=1e-5)
    tx, ty = _flat(200, 1.0)
    d = np.asarray(walker.leg_distances(walker.body_system(legs), legs, tx, ty, q)).reshape(
        4, walker.CAND_PER_SEG)
    feet = d[[1, 3]][:, 2:4]  # bottom corners of both shins
    lowest = walker.CONTACT_SKIN + 0.01
    np.testing.assert_allclose(feet.min(), lowest, atol=1e-5)
    np.testing.assert_allclose(np.abs(feet[:, 0] - feet[:, 1]), w[[1, 3]] * np.sin(0.05),
                               rtol=1e-3, atol=1e-6)
    assert d.min() >= lowest - 1e-5 and d.argmin() % walker.CAND_PER_SEG in (2, 3)  # a shin bottom


@pytest.mark.slow
def test_no_body_at_the_bounds_corners_sinks_into_flat_ground():
    """32 bodies at the corners of the morphology bounds, their first 5 zero-action steps on flat
    ground (the landing from the 1 cm start clearance): no box gets more than 5 mm into the
    contact skin; and the widest-shortest body comes to stand on the box corners of a foot (both
    bottom corners of a shin in the skin at once) within its first 15 steps, as it pivots on the
    corner it lands on. Later, a long-legged body balancing on one foot's corner sinks up to ~2 cm
    before it falls (docs/design.md, "Box legs")."""
    from poetjax import env, terrain

    legs = jnp.asarray(np.concatenate([_corner_bodies(),
                                       np.array([[14.0, 8.5, 11.2, 8.5] * 2], np.float32)]))
    n = legs.shape[0]
    s = jax.vmap(env.init, (0, 0, None))(jax.random.split(jax.random.PRNGKey(0), n), legs,
                                          terrain.flat())
    s = s.replace(push=jnp.zeros(n))
    step = jax.jit(jax.vmap(env.step))
    flat_foot = []
    for t in range(15):
        s = step(s, jnp.zeros((n, 4)))
        if t == 4:
            assert float(jnp.max(s.max_pen)) < 0.005, np.asarray(s.max_pen)
        wide = jax.tree.map(lambda a: a[-1], s)
        d = np.asarray(walker.leg_distances(walker.body_system(wide.legs), wide.legs, wide.tx,
                                            wide.ty, wide.phys.q)).reshape(4, walker.CAND_PER_SEG)
        feet = d[[1, 3]][:, 2:4] - walker.CONTACT_SKIN  # bottom corners of both shins, off the skin
        assert feet.min() > -0.005, (t, d)
        # a flat foot: both bottom corners of a shin on the ground (the other leg, splayed +-0.05
        # rad as in Box2D, may still be landing)
        flat_foot.append(bool(np.all(np.abs(feet) < 0.005, axis=1).any()))
    assert any(flat_foot), flat_foot


def test_terrain_corner_against_a_segment_side():
    """A stump's top corner poking into a box with every box corner above ground: the box-vertex
    contact sees it, leaving through the nearest face that moves the box off the solid."""
    tx = jnp.array([0, 2, 2, 2.5, 2.5, 10] + [10] * 20, jnp.float32)
    ty = jnp.array([0, 0, 0.5, 0.5, 0, 0] + [0] * 20, jnp.float32)
    ex, ez = jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0])
    box = lambda o, hw, h: contacts.box_vertex_contact(tx, ty, jnp.array(o), ex, ez,
                                                       jnp.float32(hw), jnp.float32(h))
    # a 0.2 m wide box hanging from (2.05, 1.0) down to z = 0.45 (its bottom beside the stump's
    # top at 0.5, its left part over the gap left of x = 2): the corner (2, 0.5) is 0.05 m in
    d, n, p = box([2.05, 1.0], 0.1, 0.55)
    np.testing.assert_allclose(d[0], -0.05, atol=1e-5)  # the bottom face is 0.05 m below it
    np.testing.assert_allclose(n[0], [0.0, 1.0], atol=1e-5)  # leaves upwards, through the bottom
    np.testing.assert_allclose(p[0], [2.0, 0.5], atol=1e-6)
    assert float(d[1]) > 0.3  # the stump's other top corner, 0.35 m right of the box
    # the same box higher, its side against the stump's corner from the left: pushed left
    d, n, _ = box([1.93, 1.2], 0.1, 1.0)
    np.testing.assert_allclose(d[0], -0.03, atol=1e-5)
    np.testing.assert_allclose(n[0], [-1.0, 0.0], atol=1e-5)
    # a thin box whose middle the corner has passed: still pushed back left, 4 cm deep (the
    # nearer right face would push it further onto the stump)
    d, n, _ = box([2.01, 1.2], 0.03, 1.0)
    np.testing.assert_allclose(d[0], -0.04, atol=1e-5)
    np.testing.assert_allclose(n[0], [-1.0, 0.0], atol=1e-5)
    # clear of the stump: a positive distance to the nearest corner
    d, _, _ = box([1.5, 2.0], 0.1, 1.0)
    assert float(d[0]) > 0.3


def test_only_convex_terrain_corners_are_vertex_contacts():
    """Flat ground and a pit's floor corners (concave) give no vertex contact; a pit's rims and a
    stair's nose (convex) do, with bisector normals."""
    flat_x = jnp.arange(40, dtype=jnp.float32).repeat(4) * 0.25
    convex, _, _, _ = contacts.convex_vertices(flat_x, jnp.zeros_like(flat_x), 8, 32)
    assert not bool(jnp.any(convex))
    # a pit from x = 2 to 3, 1 m deep, each point repeated as the terrain pads its slots
    tx = jnp.array([0, 1, 2, 2, 3, 3, 4, 5], jnp.float32).repeat(4)
    ty = jnp.array([0, 0, 0, -1, -1, 0, 0, 0], jnp.float32).repeat(4)
    convex, bis, vx, vy = contacts.convex_vertices(tx, ty, 0, 32)
    np.testing.assert_array_equal(np.asarray(vx), np.asarray(tx))  # the window's own points
    np.testing.assert_array_equal(np.asarray(vy), np.asarray(ty))
    kinds = np.asarray(convex).reshape(8, 4)
    np.testing.assert_array_equal(kinds.any(1), [0, 0, 1, 0, 0, 1, 0, 0])  # the two rims only
    np.testing.assert_allclose(np.asarray(bis).reshape(8, 4, 2)[2, 0], [2 ** -0.5, 2 ** -0.5],
                               atol=1e-6)  # the near rim: ground to the left, wall below
    # a box lying flat on flat ground: no vertex contact at all
    d, _, _ = contacts.box_vertex_contact(flat_x, jnp.zeros_like(flat_x), jnp.array([2.0, 0.1]),
                                          jnp.array([0.0, 1.0]), jnp.array([-1.0, 0.0]),
                                          jnp.float32(0.1), jnp.float32(1.0))
    np.testing.assert_array_equal(np.asarray(d), contacts.FAR)


def _convex_reference(tx, ty, idx):
    """convex_vertices by its definition, one gather per neighbour look-up (clipped at the ends)."""
    n = tx.shape[0]

    def distinct(i, step):
        ox, oy = tx[i], ty[i]
        for k in range(contacts.RUN, 0, -1):
            j = jnp.clip(i + step * k, 0, n - 1)
            diff = (jnp.abs(tx[j] - tx[i]) + jnp.abs(ty[j] - ty[i])) > contacts._EPS
            ox, oy = jnp.where(diff, tx[j], ox), jnp.where(diff, ty[j], oy)
        return ox, oy

    (ax, ay), (bx, by) = distinct(idx, -1), distinct(idx, 1)
    vx, vy = tx[idx], ty[idx]
    e1x, e1y, e2x, e2y = vx - ax, vy - ay, bx - vx, by - vy
    l1, l2 = jnp.sqrt(e1x * e1x + e1y * e1y), jnp.sqrt(e2x * e2x + e2y * e2y)
    ok = (l1 > 1e-6) & (l2 > 1e-6)
    l1, l2 = jnp.maximum(l1, 1e-6), jnp.maximum(l2, 1e-6)
    cross = (e1x * e2y - e1y * e2x) / (l1 * l2)
    nx, ny = -e1y / l1 - e2y / l2, e1x / l1 + e2x / l2
    ln = jnp.maximum(jnp.sqrt(nx * nx + ny * ny), 1e-6)
    return ok & (cross < -jnp.sin(contacts.CONVEX_TURN)), jnp.stack([nx / ln, ny / ln], -1)


def test_convex_vertices_window_equals_its_definition_bit_for_bit():
    """The one-gather window (the points and RUN neighbours each side) gives every neighbour the
    per-point look-up gives, at the polyline's ends too, on terrains with walls, stairs, stumps."""
    params = terrain.make(roughness=4.0, pit_gap=[0.5, 2.0], stump_height=[0.3, 1.0],
                          stair_height=[0.2, 0.6], stair_steps=4)
    for seed in range(3):
        tr = terrain.generate(jax.random.PRNGKey(seed), params)
        n, size = tr.x.shape[0], 24
        for start in (0, 1, 3, 137, 401, n - size - 1, n - size):
            got = contacts.convex_vertices(tr.x, tr.y, jnp.int32(start), size)
            want = _convex_reference(tr.x, tr.y, start + jnp.arange(size))
            np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))
            np.testing.assert_array_equal(np.asarray(got[1]).view(np.uint32),  # signed zeros too
                                          np.asarray(want[1]).view(np.uint32))
        assert bool(jnp.any(contacts.convex_vertices(tr.x, tr.y, jnp.int32(0), n)[0]))


def test_a_point_contact_reads_the_surface_off_its_window_bit_for_bit():
    """A box corner's contact (radius 0) reads the surface height off its 12-point window
    (``contacts._window_height``): bit for bit ``surface_height``'s, because no generated terrain
    has more than RUN points at one x, at every polyline x exactly (walls' tops), between them,
    and before and past the polyline; a hand-made polyline's 20 equal points at its end too."""
    params = terrain.make(roughness=4.0, pit_gap=[0.5, 2.0], stump_height=[0.3, 1.0],
                          stair_height=[0.2, 0.6], stair_steps=4)

    @jax.jit
    def both(tx, ty, xs):
        def one(x):
            start = contacts._start(tx, x, 12, back=contacts.RUN + 1)
            idx = start + jnp.arange(12)
            return (contacts._window_height(tx, start, tx[idx], ty[idx], x),
                    contacts.surface_height(tx, ty, x))
        return jax.vmap(one)(xs)

    def check(tx, ty, key):
        x = np.asarray(tx)
        xs = np.concatenate([x, (x[:-1] + x[1:]) / 2, np.nextafter(x, -np.inf),
                             np.nextafter(x, np.inf), [x[0] - 3.0, x[-1] + 3.0],
                             np.asarray(jax.random.uniform(key, (256,), minval=x[0] - 1.0,
                                                           maxval=x[-1] + 1.0))])
        got, want = both(tx, ty, jnp.asarray(xs, jnp.float32))
        np.testing.assert_array_equal(np.asarray(got).view(np.uint32),
                                      np.asarray(want).view(np.uint32))

    for seed in range(3):
        tr = terrain.generate(jax.random.PRNGKey(seed), params)
        x = np.asarray(tr.x)
        runs = np.diff(np.flatnonzero(np.diff(np.r_[-np.inf, x, np.inf]) != 0))
        assert runs.max() <= contacts.RUN and bool(np.any(np.diff(x) == 0))  # walls are there
        check(tr.x, tr.y, jax.random.PRNGKey(10 + seed))
    pts = [(4.5, 1.0)] * 4 + [(5.0, 1.0)] + [(5.0, 0.0)] * 3 + [(5.5, 0.0)] * 4 + [(6.0, 0.0)] * 20
    tx, ty = (jnp.asarray(np.array(v, np.float32)) for v in zip(*pts))
    check(tx, ty, jax.random.PRNGKey(9))


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_pgs_pair_solves_servo_against_limit_exactly(side):
    """A motor (row m, |x| <= 80) driving a joint into its limit (row u = side * row m): the pair
    update gives motor at its cap and the limit carrying the rest in one sweep; plain Gauss-Seidel
    on the two colinear rows only creeps towards that (both grow by 4 per sweep)."""
    d = 1.0
    # rows (u, m); w = a x + b; the motor wants velocity side * -4 (into the limit), the limit
    # allows velocity 0 at most in its direction
    a = jnp.array([[d, side * d], [side * d, d]])
    b = jnp.array([0.0, side * 4.0])  # w_m = v - target, target = -4 side; w_u = side v
    lo, hi = jnp.array([0.0, -80.0]), jnp.array([jnp.inf, 80.0])
    act = jnp.ones(2, bool)
    x = solver.pgs(a, b, lo, hi, jnp.zeros(2), act, 1, (1, 0), ((0, 1),), jnp.array([side]))
    np.testing.assert_allclose(np.asarray(x), [80.0, -80.0 * side], rtol=1e-6)
    w = np.asarray(a @ x + b)
    assert abs(w[0]) < 1e-4  # the limit holds velocity exactly 0
    assert w[1] * side > 0  # the motor falls short of its target: it sits at its cap
    plain = solver.pgs(a, b, lo, hi, jnp.zeros(2), act, 8, (1, 0))
    np.testing.assert_allclose(np.asarray(plain), [32.0, -32.0 * side], rtol=1e-6)


def test_pgs_pair_with_inactive_or_binding_limit():
    """With its limit row inactive the pair is a plain motor row; when the limit binds, both rows
    end complementary (limit velocity 0, motor at the bound it pushes towards) in one sweep."""
    a = jnp.array([[2.0, -2.0], [-2.0, 2.0]])
    b = jnp.array([-3.0, 1.0])  # rows (u, m), u = -m: alone the motor takes x_m = -0.5
    lo, hi = jnp.array([0.0, -80.0]), jnp.array([jnp.inf, 80.0])
    for act_u in (False, True):  # binding would need w_u < 0 at x_m = -0.5: w_u = -3 + 1 = -2
        act = jnp.array([act_u, True])
        x = np.asarray(solver.pgs(a, b, lo, hi, jnp.zeros(2), act, 1, (1, 0), ((0, 1),),
                                  jnp.array([-1.0])))
        w = np.asarray(a @ x + b)
        if not act_u:
            np.testing.assert_allclose(x, [0.0, -0.5], atol=1e-6)
        else:  # at x_m = -0.5 the limit would see w_u = -2 < 0: it binds
            np.testing.assert_allclose(x, [81.5, 80.0], rtol=1e-6)
            assert abs(w[0]) < 1e-4 and w[1] < 0.0  # w_m < 0 at the upper bound: complementary


@pytest.mark.parametrize("sweeps", [1, 8])
def test_pgs_impulse_matches_pgs_on_walker_rows(sweeps):
    """The physics step's PGS (v = M^-1 J^T x kept, A never formed; unit motor rows, colinear
    limit/motor pairs, soft rows' reg) gives the same iterates as ``pgs`` on A = J M^-1 J^T +
    diag(reg), batched (vmap: every entry its own array) and per walker."""
    rng = np.random.default_rng(3)
    nb, r, nq = 4, constraints.NUM_ROWS, constraints.NQ
    side = rng.choice([-1.0, 1.0], size=(nb, 4)).astype(np.float32)
    rows = rng.normal(size=(nb, r, nq)).astype(np.float32)
    eye = np.eye(nq, dtype=np.float32)[constraints.HINGE_DOFS]
    rows[:, constraints.LIMIT_ROWS] = eye[None] * side[..., None]
    rows[:, constraints.MOTOR_ROWS] = eye[None]
    m = rng.normal(size=(nb, nq, nq))
    minv = np.linalg.inv(m @ np.swapaxes(m, 1, 2) + 2.0 * np.eye(nq)).astype(np.float32)
    reg = np.where(rng.random((nb, r)) < 0.3, 0.05, 0.0).astype(np.float32)
    reg[:, 2 * constraints.NUM_SLOTS:] = 0.0  # as in the step: only contact rows are soft
    b = (rng.normal(size=(nb, r)) * 2).astype(np.float32)
    lo = np.zeros((nb, r), np.float32)
    hi = np.full((nb, r), np.inf, np.float32)
    lo[:, constraints.MOTOR_ROWS], hi[:, constraints.MOTOR_ROWS] = -1.5, 1.5
    active = rng.random((nb, r)) < 0.7
    active[:, constraints.MOTOR_ROWS] = True
    x0 = np.abs(rng.normal(size=(nb, r))).astype(np.float32)

    def dense(rows, minv, reg, b, lo, hi, x0, active, side):
        a = rows @ minv @ rows.T + jnp.diag(reg)
        return solver.pgs(a, b, lo, hi, x0, active, sweeps, constraints.ROW_ORDER,
                          constraints.PAIRS, side)

    def impulse(rows, minv, reg, b, lo, hi, x0, active, side):
        return solver.pgs_impulse(rows, minv @ rows.T, b, lo, hi, x0, active, sweeps,
                                  constraints.ROW_ORDER, constraints.PAIRS, side, reg,
                                  constraints.UNIT_ROWS)

    args = [jnp.asarray(v) for v in (rows, minv, reg, b, lo, hi, x0, active, side)]
    want = np.asarray(jax.vmap(dense)(*args))
    got = np.asarray(jax.jit(jax.vmap(impulse))(*args))
    one = np.asarray(impulse(*[v[1] for v in args]))
    scale = np.abs(want).max()
    assert scale > 0.1 and np.count_nonzero(want) > nb * 8  # a problem with real forces in it
    np.testing.assert_allclose(got, want, atol=2e-4 * scale)
    np.testing.assert_allclose(one, want[1], atol=2e-4 * scale)
    assert np.all(got[~active] == 0.0)
    assert np.all((got >= lo - 1e-6) & (got <= hi + 1e-6))
