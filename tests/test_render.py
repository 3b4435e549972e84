"""poetjax.render: pictures are written, the drawn body has the pose and sizes the state implies
(checked against brax's forward kinematics), and GIFs have the expected number of frames.

All but the last test are pure numpy / matplotlib; the last rolls out real physics (a jitted
``env.init`` and ``env.step``: ~10-30 s to compile on 2 CPU cores unless the compilation cache
already holds them, e.g. from the 01_walker notebook run by test_notebooks).
"""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax import kinematics
from PIL import Image

from poetjax import morphology, policy, render, terrain, walker
from poetjax.morphology import SCALE

LEGS = np.array([6.0, 40.0, 5.0, 30.0, 12.0, 25.0, 9.0, 50.0], np.float32)  # asymmetric body
Q = np.array([6.0, 3.4, 0.3, 0.5, -1.0, -0.4, -0.6], np.float32)  # tilted hull, bent legs


def _flat_xy():
    x = np.linspace(0.0, 20.0, 41)
    return x, np.full_like(x, 1.0)


def _corners(patch):
    xy = np.asarray(patch.get_xy())
    return xy[:4]  # matplotlib closes the polygon by repeating the first vertex


def test_png_is_written_and_not_blank(tmp_path):
    path = tmp_path / "walker.png"
    fig = render.plot_walker(Q, LEGS, *_flat_xy(), path=path, title="test")
    assert path.stat().st_size > 5_000
    img = np.asarray(Image.open(path).convert("RGB"))
    w, h = fig.get_size_inches() * fig.dpi
    assert img.shape == (round(h), round(w), 3)
    colours = {tuple(c) for c in img.reshape(-1, 3)[::7]}
    assert len(colours) > 20  # sky, ground, hull, legs, edges, text
    hull = np.round(np.array(render.HULL_FACE) * 255)
    assert (np.abs(img.astype(float) - hull).sum(-1) < 6).sum() > 200  # the hull is visible


def test_leg_rectangles_have_the_leg_sizes_and_pose():
    fig = render.new_figure()
    ax = fig.add_subplot(1, 1, 1)
    arts = render.draw(ax, Q, LEGS, _flat_xy())
    assert set(arts) == {"terrain", "hull", *render.SEGMENTS}
    assert {p.get_gid() for p in ax.patches} == {"terrain", "hull", *render.SEGMENTS}

    # brax forward kinematics of the same body: link origins = hip (thighs) and knees (shins)
    x, _ = kinematics.forward(walker.body_system(jnp.asarray(LEGS)), jnp.asarray(Q), jnp.zeros(7))
    link_xz = np.asarray(x.pos)[:, [0, 2]]  # links: hull, thigh_l, shin_l, thigh_r, shin_r
    th = Q[2]
    rl, rr = walker.HIP_REFERENCE  # Box2D's hip reference angles: the thighs' splay at hip 0
    angles = {"thigh_l": th + rl + Q[3], "shin_l": th + rl + Q[3] + Q[4],
              "thigh_r": th + rr + Q[5], "shin_r": th + rr + Q[5] + Q[6]}
    for n, name in enumerate(render.SEGMENTS):
        c = _corners(arts[name])
        w, h = LEGS[2 * n] / SCALE, LEGS[2 * n + 1] / SCALE
        sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
        np.testing.assert_allclose(sides, [w, h, w, h], rtol=1e-6, err_msg=name)
        np.testing.assert_allclose(np.dot(c[1] - c[0], c[2] - c[1]), 0.0, atol=1e-9)  # a rectangle
        top, bottom = c[:2].mean(0), c[2:].mean(0)
        np.testing.assert_allclose(top, link_xz[n + 1], atol=1e-5, err_msg=name)  # hangs from its joint
        a = angles[name]
        np.testing.assert_allclose(bottom - top, h * np.array([np.sin(a), -np.cos(a)]), atol=1e-6)
    # each shin starts where its thigh ends
    np.testing.assert_allclose(_corners(arts["shin_l"])[:2].mean(0),
                               _corners(arts["thigh_l"])[2:].mean(0), atol=1e-9)
    np.testing.assert_allclose(_corners(arts["shin_r"])[:2].mean(0),
                               _corners(arts["thigh_r"])[2:].mean(0), atol=1e-9)
    np.testing.assert_allclose(np.asarray(arts["hull"].get_xy())[:5],
                               np.asarray(walker.hull_polygon(jnp.asarray(Q))), atol=1e-5)


def test_hull_and_standing_pose():
    hull = render.hull_vertices(Q)
    np.testing.assert_allclose(hull, np.asarray(walker.hull_polygon(jnp.asarray(Q))), atol=1e-5)
    q = render.standing_q(LEGS, x=2.0, ground=0.5)
    feet = render.leg_corners(q, LEGS)[[1, 3], 2:].reshape(-1, 2)
    assert np.isclose(feet[:, 1].min(), 0.5)  # the longer leg touches the ground
    # the same pose as env.reset's start (minus its clearance: skin + 1 cm)
    q0 = np.asarray(walker.initial_q(jnp.asarray(LEGS), 0.5, 2.0, clearance=0.0))
    np.testing.assert_allclose(q, q0, atol=1e-6)


def test_draw_accepts_a_state_and_checks_shapes():
    fig = render.new_figure()
    ax = fig.add_subplot(1, 1, 1)
    # anything shaped like env.WalkerState: its q, legs and terrain are used
    x, y = _flat_xy()
    state = types.SimpleNamespace(phys=types.SimpleNamespace(q=jnp.asarray(Q)),
                                  legs=jnp.asarray(LEGS), tx=jnp.asarray(x), ty=jnp.asarray(y))
    from_state = render.draw(ax, state)
    from_q = render.draw(fig.add_subplot(2, 1, 2), Q, LEGS, (x, y))
    for name in ("terrain", "hull", *render.SEGMENTS):
        np.testing.assert_allclose(from_state[name].get_xy(), from_q[name].get_xy(), atol=1e-6)
    with pytest.raises(ValueError, match="legs"):
        render.draw(ax, Q, None)
    with pytest.raises(ValueError, match="q"):
        render.draw(ax, Q[:3], LEGS)
    arts = render.draw(ax, Q, LEGS, None, view=(0.0, 10.0))
    assert arts["terrain"] is None and ax.get_xlim() == (0.0, 10.0)


def test_morphology_strip_and_terrain(tmp_path):
    d = morphology.DEFAULT_LEGS
    bodies = [d, morphology.LOW, morphology.HIGH]
    fig = render.morphology_strip(bodies, ["default", "low", "high"], path=tmp_path / "strip.png")
    assert (tmp_path / "strip.png").stat().st_size > 2_000
    ax = fig.axes[0]
    legs_patches = [p for p in ax.patches if p.get_gid() in render.SEGMENTS]
    assert len(legs_patches) == 4 * len(bodies)
    # every body stands on the ground (z = 0) with its longer leg
    lows = [min(_corners(p)[:, 1].min() for p in legs_patches[4 * i:4 * i + 4]) for i in range(3)]
    np.testing.assert_allclose(lows, 0.0, atol=1e-6)  # walker.leg_depth is float32
    with pytest.raises(ValueError):
        render.morphology_strip(bodies, ["only one label"])

    tr = terrain.generate(jax.random.PRNGKey(0), terrain.make(pit_gap=(1.0, 3.0)))
    ax = render.plot_terrain(tr.x, tr.y, title="pits")
    ax.figure.savefig(tmp_path / "terrain.png")
    assert (tmp_path / "terrain.png").stat().st_size > 2_000


def test_write_gif_frame_count(tmp_path):
    """A synthetic rollout (no physics): every ``every``-th frame of T+1 recorded states."""
    t = 9
    q = np.tile(render.standing_q(morphology.DEFAULT_LEGS, x=4.0, ground=1.0), (t + 1, 1))
    q[:, 0] += np.linspace(0.0, 1.0, t + 1)
    q[:, 3] = np.linspace(0.0, 0.8, t + 1)
    x, y = _flat_xy()
    ro = render.Rollout(q=q, reward=np.zeros(t + 1), ret=np.zeros(t + 1), done=np.zeros(t + 1, bool),
                        tx=x, ty=y, legs=morphology.DEFAULT_LEGS)
    path = tmp_path / "synthetic.gif"
    n = render.write_gif(ro, path, every=3)
    assert n == len(range(0, t + 1, 3)) == 4
    assert Image.open(path).n_frames == n


def test_rollout_gif_real_physics(tmp_path):
    steps, every = 12, 2
    path = tmp_path / "rollout.gif"
    w = policy.init(jax.random.PRNGKey(1))
    # max_steps 30 as test_watch.py's clips: one compiled act_step program for both files
    ro = render.rollout_gif(jax.random.PRNGKey(0), w, morphology.DEFAULT_LEGS, terrain.flat(), path,
                            steps=steps, every=every, max_steps=30)
    assert ro.q.shape == (steps + 1, walker.NQ) and np.all(np.isfinite(ro.q))
    assert ro.tx.shape == ro.ty.shape == (terrain.NUM_POINTS,)
    assert not np.allclose(ro.q[-1], ro.q[0])  # the body moved
    # the start pose: legs straight down, the hull close above its starting height
    assert np.isclose(ro.q[0, 0], terrain.START_X, atol=0.05)
    # returns accumulate the step rewards while the episode runs
    end = int(np.argmax(ro.done)) if ro.done.any() else steps
    np.testing.assert_allclose(ro.ret[:end + 1], np.cumsum(ro.reward[:end + 1]), atol=1e-3)
    with Image.open(path) as img:
        assert img.n_frames == len(range(0, steps + 1, every)) == 7
