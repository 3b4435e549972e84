"""The parity harness against gymnasium's Box2D walker (experiments.parity, experiments.box2d_walker):
the numpy controller, the flat subclass, the replayed push and ground, and the settled stance."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from runhelpers import es_walker_weights
from scipy import stats

from experiments import box2d_walker as b2
from experiments import parity
from poetjax import contacts, policy, terrain, walker


def test_numpy_policy_equals_poetjax_policy():
    # small integers: every product and sum is exact in float32, so any layout or order slip shows
    rng = np.random.default_rng(0)
    w = rng.integers(-2, 3, policy.NUM_WEIGHTS).astype(np.float32)
    obs = rng.integers(-2, 3, (16, 24)).astype(np.float32)
    expect = np.asarray(jax.vmap(policy.apply, (None, 0))(jnp.asarray(w), jnp.asarray(obs)))
    np.testing.assert_array_equal(b2.policy_apply(w, obs), expect)
    # U(-1, 1) weights as policy.init draws them: equal up to float32 summation order
    w = np.asarray(policy.init(jax.random.PRNGKey(3)))
    obs = rng.uniform(-1, 1, (16, 24)).astype(np.float32)
    expect = np.asarray(jax.vmap(policy.apply, (None, 0))(jnp.asarray(w), jnp.asarray(obs)))
    np.testing.assert_allclose(b2.policy_apply(w, obs), expect, rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="weights"):
        b2.policy_apply(w[:-1], obs[0])


def test_flat_subclass_is_flat_and_grass_is_gymnasiums():
    flat = b2.terrain_and_push(4, "flat")["terrain_y"]
    np.testing.assert_array_equal(flat, b2.bw.TERRAIN_HEIGHT)
    assert flat.shape == (b2.bw.TERRAIN_LENGTH,)
    grass = b2.terrain_and_push(4, "grass")["terrain_y"]
    assert np.ptp(grass) > 0.1  # gymnasium's roughness-1 grass
    np.testing.assert_allclose(grass[:b2.bw.TERRAIN_STARTPAD], b2.bw.TERRAIN_HEIGHT, atol=0.05)
    # push 0 on flat ground: the seed no longer matters, the episodes are identical
    acts = parity.gait_actions(40)
    a = b2.episode(1, "flat", actions=acts, push=0.0, trajectory=True)["pose"]
    b = b2.episode(9, "flat", actions=acts, push=0.0, trajectory=True)["pose"]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[:, 3], b2.bw.TERRAIN_HEIGHT)
    with pytest.raises(ValueError, match="terrain"):
        b2.episode(0, "hardcore", actions=acts)


def test_recorded_push_is_the_push_gymnasium_applied():
    acts = parity.gait_actions(30)
    got = b2.terrain_and_push(3, "flat")
    assert 0.0 < abs(got["push"]) <= b2.bw.INITIAL_RANDOM
    # grass draws its heights from the same generator first, so its push differs
    assert b2.terrain_and_push(3, "grass")["push"] != got["push"]
    own = b2.episode(3, "flat", actions=acts, trajectory=True)
    assert own["push"] == got["push"]
    # seed 7 forced to seed 3's push replays seed 3's episode exactly (flat ground is seedless)
    replay = b2.episode(7, "flat", actions=acts, push=got["push"], trajectory=True)
    np.testing.assert_array_equal(replay["pose"], own["pose"])
    other = b2.episode(7, "flat", actions=acts, trajectory=True)
    assert np.abs(other["pose"] - own["pose"]).max() > 1e-4
    with pytest.raises(ValueError, match="push"):
        b2.episode(0, "flat", actions=acts, push=float("nan"))


def test_gymnasium_ground_replays_in_poetjax():
    y = b2.terrain_and_push(5, "grass")["terrain_y"]
    tx, ty = parity.gym_polyline(y)
    xs = np.linspace(0.0, terrain.TERRAIN_END, 997).astype(np.float32)
    got = np.asarray(jax.vmap(contacts.surface_height, (None, None, 0))(
        jnp.asarray(tx), jnp.asarray(ty), jnp.asarray(xs)))
    gx = np.arange(b2.bw.TERRAIN_LENGTH) * b2.bw.TERRAIN_STEP
    np.testing.assert_allclose(got, np.interp(xs, gx, y), atol=1e-5)
    # gymnasium's flat ground replays as exactly poetjax's own flat polyline
    fx, fy = parity.gym_polyline(b2.terrain_and_push(0, "flat")["terrain_y"])
    own = terrain.generate(jax.random.PRNGKey(0), terrain.flat())
    np.testing.assert_array_equal(fx, np.asarray(own.x))
    np.testing.assert_allclose(fy, np.asarray(own.y), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="terrain_y"):
        parity.gym_polyline(y[:-1])


def test_ks_statistic_matches_scipy():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=50), rng.normal(0.5, 1.0, size=70)
    assert np.isclose(parity.ks_statistic(a, b), stats.ks_2samp(a, b).statistic)
    assert parity.ks_statistic(a, a) == 0.0


@pytest.fixture(scope="module")
def stance():
    return parity.settled_stance()


@pytest.mark.slow
def test_settled_stance_runs_and_box2d_stands_on_the_hold(stance):
    for name in ("zero", "rest", "held"):
        for side in ("gymnasium", "poetjax"):
            v = stance[name][side]
            assert np.isfinite(v["height"]) and np.isfinite(v["angle"]), (name, side, v)
    # Box2D's walker stands on straight legs under the holding controller: 2.559 m measured
    # (hip anchor 8/30 m + thigh 34/30 m + shin 34/30 m at knee -0.1 rad, + the box foot's depth)
    g = stance["held"]["gymnasium"]
    assert abs(g["height"] - 2.559) < 0.005 and abs(g["angle"]) < 0.05, g
    # with zero torque it does not stand: it folds and falls on its hull (step 118 measured)
    assert stance["gym_zero_action_fall_step"] is not None
    assert 60 < stance["gym_zero_action_fall_step"] < 200
    # poetjax's walker comes to rest on its legs after landing (step 25), hull above ground
    p = stance["rest"]["poetjax"]
    assert 1.0 < p["height"] < 2.6 and abs(p["angle"]) < 0.3, p


@pytest.mark.slow
def test_held_stance_height_within_1cm_of_box2d(stance):
    assert abs(stance["held"]["gap"]["height"]) < 0.01, stance["held"]
    assert abs(stance["held"]["gap"]["angle"]) < 0.05, stance["held"]


@pytest.mark.slow
def test_limp_walker_kneels_as_box2d_from_the_same_state():
    """Zero motor torque from Box2D's state after its reset step (knees at -0.88 rad): both
    walkers fold their knees to the lower limit (-1.6) within 20 steps and their hulls stay within
    10 cm at steps 25 and 60 (measured 2 cm); from the assembled start (knees straight, every joint
    satisfied) neither kneels: both stand on straight knees and tip over as one body."""
    r = parity.limp_walker()
    low = walker.KNEE_LIMIT[0]
    for side in ("gymnasium", "poetjax"):
        assert max(r["box2d_reset"][side]["knees_20"]) < low + 0.1, (side, r["box2d_reset"])
        assert min(r["assembled"][side]["knees_20"]) > -0.2, (side, r["assembled"])
    for start in ("box2d_reset", "assembled"):
        for t in parity.LIMP_STEPS:
            assert abs(r[start]["gap"][f"height_{t}"]) < 0.10, (start, r[start])
    # kneeling drops the hull by about 0.5 m; the straight-kneed walker stays up
    assert r["box2d_reset"]["poetjax"]["height_25"] < r["assembled"]["poetjax"]["height_25"] - 0.4
    # an evolved body (the long Static run's best, docs/ga_walk) in both simulators: from Box2D's
    # state it stands 0.74 m taller and the two agree within 10 cm (measured 0.5 / 5 cm at steps
    # 25 / 60). Not asserted, measured (docs/ga_walk/box2d.json "limp"): from the assembled start
    # poetjax's long leg folds sooner (hull 0.47 m lower at step 25), and the earlier run's best
    # [9.7, 59.2, 9.7, 33.8, 2.0, 28.2, 1.6, 24.9] from Box2D's state ends 0.9 m lower at step 60
    e = parity.limp_walker(legs=np.array([10.1, 43.3, 3.5, 21.8, 9.8, 48.1, 6.1, 51.6], np.float32))
    for side in ("gymnasium", "poetjax"):
        assert e["box2d_reset"][side]["height_25"] > r["box2d_reset"][side]["height_25"] + 0.5
    for t in parity.LIMP_STEPS:
        assert abs(e["box2d_reset"]["gap"][f"height_{t}"]) < 0.10, e["box2d_reset"]


def test_open_loop_replay_parts_within_tens_of_steps_even_for_the_es_walker():
    """Box2D's actions of the ES walker (docs/learning/walker.npz, which scores alike in both
    closed-loop) replayed open-loop in poetjax from Box2D's state: the same start, agreement for
    the first steps (a wrong state copy or an action off by one step parts at once), then parted
    within tens of steps (measured: hull angle at step 8, hull x at 24): the simulators agree per
    step, not over an uncorrected episode. Reuses the limp test's one-walker step program."""
    r = parity.open_loop_replay(es_walker_weights(), steps=300)
    np.testing.assert_allclose(r["box2d"][0], r["poetjax"][0], atol=1e-6)
    assert r["actions"].shape == (300, 4)  # it walks the 300 steps in Box2D
    assert 0.5 < r["torque"] < 0.9, r["torque"]  # measured 0.72: not saturated
    p = r["parted"]
    assert p["angle"] is not None and p["x"] is not None, p
    assert 5 <= p["angle"] <= 60 and 15 <= p["x"] <= 100, p
    # hull and knees agree over the first 5 steps (measured within 1.5 cm / 0.015 rad); the
    # right hip, a stance leg's partial-torque motor while both knees fold at full speed, parts
    # first (0.16 rad in Box2D against 0.00 at step 4; docs/parity.md): measured, not asserted
    cols = [0, 1, 2, 4, 6]
    assert np.abs(r["box2d"][:5, cols] - r["poetjax"][:5, cols]).max() < 0.05


def test_heuristic_walk_plays_gymnasiums_controller_in_both():
    r = parity.heuristic_walk((0,), max_steps=40)[0]
    for side in ("gymnasium", "poetjax"):
        assert r[side]["length"] == 40 and not r[side]["fell"], side  # capped, standing
        assert 4.4 < r[side]["final_x"] < 5.0, side  # from x = 4.67 m, 0.8 s of a gait
    assert r["poetjax"]["ret"] < 0 and r["gymnasium"]["ret"] < 0  # torque cost, no fall


def test_heuristic_gait_from_a_box2d_state_tracks_box2d():
    """From Box2D's state at step 30 of gymnasium's heuristic (standing on one bent leg), the two
    simulators agree for the next 60 steps to 2 cm in hull x / height and 0.05 rad in every angle
    (measured 70 steps; without the 2 cm contact skin the supporting hip swung back within 15 and
    the hull sank 1.3 m, docs/design.md)."""
    r = parity.heuristic_tracking(start=30, steps=60)
    assert r["steps"] == 60 and r["tracked_steps"] == 60, r
    assert r["max_gap"]["height"] < 0.02 and r["max_gap"]["joints"] < 0.05, r


def test_box2d_state_maps_onto_poetjax_coordinates():
    """Box2D's bodies placed by poetjax's kinematics from box2d_generalized's q: the knee joints
    land on Box2D's knee anchors (to Box2D's own joint error), and one_step_gaps runs."""
    from brax import kinematics
    from poetjax import morphology, walker

    e = b2.ParityWalker(flat=True)
    e.reset(seed=3)
    for _ in range(15):
        e.step(np.array([0.5, -0.5, -0.3, 0.8], np.float32))
    q, qd = parity.box2d_generalized(e)
    assert q.shape == qd.shape == (7,) and np.isfinite(qd).all()
    sys = walker.with_morphology(walker.template(), jnp.asarray(morphology.DEFAULT_LEGS))
    x, _ = kinematics.forward(sys, jnp.asarray(q), jnp.zeros(7))
    for link, joint in ((2, e.joints[1]), (4, e.joints[3])):  # shin links, knee joints
        anchor = np.array([joint.anchorA.x, joint.anchorA.y])
        np.testing.assert_allclose(np.asarray(x.pos[link])[[0, 2]], anchor, atol=0.01)
    gaps = parity.one_step_gaps(steps=4)["rms_qd_gap"]["all"]
    assert len(gaps) == 7 and np.isfinite(gaps).all()
