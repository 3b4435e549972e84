"""The Box2D reference walker with other leg sizes (``experiments.box2d_walker.ParityWalker(legs=)``):
the default sizes are gymnasium's walker exactly, other sizes build boxes of those sizes."""

import numpy as np
import pytest
from runhelpers import es_walker_weights as _weights  # a gait that walks in gymnasium's Box2D

from experiments import box2d_walker as b2
from poetjax import morphology

SCALE = b2.bw.SCALE


def test_default_sizes_are_gymnasiums_walker_exactly():
    w = _weights()
    plain = b2.episode(3, "flat", weights=w, max_steps=300, trajectory=True)
    sized = b2.episode(3, "flat", weights=w, max_steps=300, trajectory=True,
                       legs=morphology.DEFAULT_LEGS)
    assert plain["ret"] == sized["ret"] and plain["length"] == sized["length"] == 300
    np.testing.assert_array_equal(plain["pose"], sized["pose"])
    assert plain["final_x"] > 15.0  # it walks: a rebuild that broke the legs would fall


def test_other_sizes_build_boxes_of_those_sizes_and_walk_differently():
    legs = np.array([10.1, 43.3, 3.5, 21.8, 9.8, 48.1, 6.1, 51.6], np.float32)  # an evolved body
    morphology.validate(legs)
    env = b2.ParityWalker(flat=True, legs=legs)
    env.reset(seed=3)
    size = legs.reshape(4, 2) / SCALE  # left upper, left lower, right upper, right lower (w, h)
    for body, (w, h) in zip(env.legs, size):
        np.testing.assert_allclose(body.mass, w * h, rtol=1e-5)  # density 1: mass = area
        xs, ys = zip(*body.fixtures[0].shape.vertices)
        np.testing.assert_allclose([max(xs) - min(xs), max(ys) - min(ys)], [w, h], rtol=1e-5)
    assert len(env.joints) == 4 and env.joints[0].bodyB == env.legs[0]
    assert env.joints[1].bodyA == env.legs[0] and env.joints[1].bodyB == env.legs[1]
    assert env.joints[0].bodyB != env.legs[1]  # (equality is by body, not by wrapper)
    # the hull spawns at the ground plus the longer leg (gymnasium's: plus 2 LEG_H); the reset
    # step's joint correction then lifts it by ~0.1 m (gymnasium's own walker: 0.084 m)
    rise = env.hull.position.y - b2.bw.TERRAIN_HEIGHT - max(size[0, 1] + size[1, 1],
                                                            size[2, 1] + size[3, 1])
    assert 0.0 < rise < 0.2, rise
    env.close()
    w = _weights()
    a = b2.episode(3, "flat", weights=w, max_steps=200, legs=legs)
    b = b2.episode(3, "flat", weights=w, max_steps=200)
    assert np.isfinite(a["ret"]) and a["ret"] != b["ret"]
    # the task list carries the body to the episode
    (task,) = b2.controller_tasks([w], [3], "flat", 200, legs=legs)
    assert b2.episodes([task], processes=1)[0]["ret"] == a["ret"]


def test_bad_sizes_are_refused_naming_them():
    with pytest.raises(ValueError, match=r"legs = \[8.0, 34.0\] is invalid: must be 8 finite"):
        b2.ParityWalker(legs=[8.0, 34.0])
    bad = np.array(morphology.DEFAULT_LEGS, np.float64)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="legs = .* is invalid"):
        b2.controller_tasks([_weights()], [0], "flat", legs=bad)
    env = b2.ParityWalker(legs=morphology.DEFAULT_LEGS)
    with pytest.raises(ValueError, match="do not match legs"):
        b2.episode(0, "flat", weights=_weights(), env=env, legs=2 * morphology.DEFAULT_LEGS)
    env.close()


def test_assembled_start_poses_any_body_with_its_joints_satisfied():
    """``episode(assembled=)``: poetjax's start (``assemble``) for gymnasium's body and others:
    joint anchors coincide, the lowest corner sits the clearance above the ground, and the ES
    walker still walks from it."""
    for legs in (None, [10.1, 43.3, 3.5, 21.8, 9.8, 48.1, 6.1, 51.6]):
        env = b2.ParityWalker(flat=True, legs=legs)
        env.reset(seed=0)
        b2.assemble(env, 0.03)
        for j in env.joints:
            np.testing.assert_allclose(j.anchorA, j.anchorB, atol=1e-6)
        low = min(min(b.GetWorldPoint(v)[1] for v in b.fixtures[0].shape.vertices)
                  for b in env.legs)
        np.testing.assert_allclose(low - b2.bw.TERRAIN_HEIGHT, 0.03, atol=1e-6)
        env.close()
    default = b2.ParityWalker(flat=True)
    default.reset(seed=0)
    b2.assemble(default, 0.03)
    sized = b2.ParityWalker(flat=True, legs=morphology.DEFAULT_LEGS)
    sized.reset(seed=0)
    b2.assemble(sized, 0.03)
    for a, b in zip(default.legs, sized.legs):  # the two ways of posing gymnasium's body agree
        np.testing.assert_allclose(a.position, b.position, atol=1e-9)
    w = _weights()
    r = b2.episode(3, "flat", weights=w, max_steps=300, assembled=0.03)
    assert r["length"] == 300 and r["final_x"] > 15.0
    assert r["ret"] != b2.episode(3, "flat", weights=w, max_steps=300)["ret"]
