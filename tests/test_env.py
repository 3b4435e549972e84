"""Episode semantics on CPU with a batch of 4 bodies: one compiled step program. A reset is
``env.init`` and then ``env.step`` (on a state from ``init`` it is the reset step, what
``env.reset`` does and every batched rollout runs), so no reset program compiles."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import constraints, env, evaluate, morphology, policy, terrain, walker

B = 4
LEGS = jnp.stack([morphology.default_legs(), jnp.asarray(morphology.LOW),
                  jnp.asarray(morphology.HIGH), morphology.sample(jax.random.PRNGKey(5))])
init_b = jax.jit(jax.vmap(env.init, (0, 0, None)))
step_b = jax.jit(jax.vmap(env.step))
step_1 = jax.jit(env.step)
HARD = terrain.make(roughness=3.0, pit_gap=(2.0, 4.0), stump_height=(1.0, 2.0),
                    stair_height=(1.0, 2.0), stair_steps=5)


def _reset(seed=0, params=None, legs=LEGS):
    s = init_b(jax.random.split(jax.random.PRNGKey(seed), B), legs,
               terrain.flat() if params is None else params)
    return step_b(s, jnp.zeros((B, 4)))  # the reset step (its action is ignored)


def _finite(tree):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree)
               if jnp.issubdtype(x.dtype, jnp.floating))


def test_reset_observation_layout():
    s = _reset()
    assert s.obs.shape == (B, 24) and s.reward.shape == (B,)
    np.testing.assert_array_equal(s.t, 0)
    np.testing.assert_array_equal(s.reward, 0.0)
    assert not bool(s.done.any())
    # hull x starts at TS * 20 / 2, nudged only by the +-5 N push of the first step
    np.testing.assert_allclose(s.hull_pos[:, 0], terrain.START_X, atol=0.01)


def test_lidar_on_flat_ground_reads_analytic_fractions():
    s = _reset(1)
    q = np.asarray(s.phys.q)
    for b in range(B):
        height = q[b, 1] - terrain.TERRAIN_HEIGHT
        ang = 0.15 * np.arange(10)
        # rays rotate with the world, not the hull (as in Box2D's walker)
        expect = np.minimum(height / np.cos(ang) / env.LIDAR_RANGE, 1.0)
        np.testing.assert_allclose(s.obs[b, 14:], expect, atol=2e-4)


def test_reward_of_a_step_equals_reference_formula():
    s0 = _reset(2)
    a = jnp.array([[0.5, -2.0, 0.1, 0.0]] * B)
    s1 = step_b(s0, a)
    q0, q1 = np.asarray(s0.phys.q), np.asarray(s1.phys.q)
    shaping = lambda q: 130 * q[:, 0] / 30 - 5 * np.abs(q[:, 2])
    expect = shaping(q1) - shaping(q0) - 0.00035 * 80 * np.clip(np.abs(np.asarray(a)), 0, 1).sum(-1)
    live = ~np.asarray(s1.fell)
    assert live.all()
    np.testing.assert_allclose(s1.reward, expect, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(s1.ret, s1.reward, rtol=1e-6)
    np.testing.assert_array_equal(s1.t, 1)


def test_tipped_walker_ends_with_fall_penalty():
    s = _reset(3)
    # upside down, legs in the air, the hull's back 0.1 m into the ground
    q = s.phys.q.at[:, 1].set(terrain.TERRAIN_HEIGHT + 0.2).at[:, 2].set(np.pi)
    s = s.replace(phys=s.phys.replace(q=q))
    s1 = step_b(s, jnp.zeros((B, 4)))
    np.testing.assert_array_equal(s1.reward, env.FALL_REWARD)
    assert bool(s1.done.all()) and bool(s1.fell.all())
    # a done episode is frozen: no more reward, no more time
    s2 = step_b(s1, jnp.ones((B, 4)))
    np.testing.assert_array_equal(s2.t, s1.t)
    np.testing.assert_array_equal(s2.ret, s1.ret)
    np.testing.assert_array_equal(s2.phys.q, s1.phys.q)


def test_walking_backwards_past_the_start_is_a_fall():
    s = _reset(4)
    s = s.replace(phys=s.phys.replace(q=s.phys.q.at[:, 0].set(-0.01)))
    s1 = step_b(s, jnp.zeros((B, 4)))
    np.testing.assert_array_equal(s1.reward, env.FALL_REWARD)


def test_zero_action_stays_finite_without_sinking():
    s = _reset(5)
    for _ in range(150):
        s = step_b(s, jnp.zeros((B, 4)))
    assert _finite(s)
    assert float(jnp.max(s.max_pen)) < 0.02  # legs never sink more than 2 cm
    assert float(jnp.max(jnp.abs(s.phys.qd))) < 20.0
    # limp legs fold and the walker ends on its hull, as in Box2D's walker with zero torque
    assert bool(jnp.all(s.done | (s.t == 150)))


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_joint_limits_hold_under_full_torque(sign):
    s = _reset(6)
    worst = np.zeros(B)
    for t in range(40):
        s = step_b(s, jnp.full((B, 4), sign * 1.0, jnp.float32))
        if t >= 5:  # the initial knee angle 0 lies outside [-1.6, -0.1]; give it a few steps
            qh = np.asarray(s.phys.q)[:, walker.HINGE_DOFS]
            live = ~np.asarray(s.done)[:, None]
            over = np.maximum(qh - walker.LIMIT_HI, walker.LIMIT_LO - qh) * live
            worst = np.maximum(worst, over.max(1))
    # every body holds its limits, the lightest legs (0.015 kg under a 5.4 kg hull) included:
    # the plain-PGS solver of d20f02c^ (no exact limit/motor pairs, no welded warm start) let them
    # overshoot by 0.28 rad
    assert worst.max() < 0.05, worst
    np.testing.assert_array_equal(s.max_limit >= worst - 1e-6, True)  # the episode stat sees it


def test_lightest_legs_hold_limits_under_random_controllers():
    """Random full-scale controllers on rough ground, the lightest legs, 100 steps: the recorded
    overshoot stays within Box2D's 2 degree angular slop. Measured on these 12 episodes: worst
    0.035 rad with the position solve (0.31 without it, with the contact skin; 0.28 with box legs
    before the skin, 0.11 with the sphere-ended legs of 2ccec7a; the plain-PGS solver of d20f02c^
    0.55 rad), see docs/design.md."""
    legs = jnp.broadcast_to(jnp.asarray(morphology.LOW), (B, 8))
    worst = []
    for seed in (2, 4, 5):
        s = _reset(20 + seed, terrain.make(roughness=2.0), legs)
        w = policy.init(jax.random.PRNGKey(seed), B)
        for _ in range(100):
            s = step_b(s, jax.vmap(policy.apply)(w, s.obs))
        assert _finite(s.phys)
        worst.append(np.asarray(s.max_limit))
    worst = np.concatenate(worst)
    assert worst.max() < constraints.LIMIT_SLOP + 0.01, worst


def test_extreme_bodies_on_hard_terrain_stay_finite():
    s = _reset(7, HARD)
    w = policy.init(jax.random.PRNGKey(1), B) * 30.0
    for _ in range(60):
        a = jax.vmap(policy.apply)(w, s.obs)
        s = step_b(s, a)
    assert _finite(s.obs) and _finite(s.phys)
    assert float(jnp.max(s.max_pen)) < 0.1


def test_batch_agrees_with_one_by_one():
    s = _reset(8, terrain.make(roughness=1.0, stump_height=(0.2, 0.4)))
    w = policy.init(jax.random.PRNGKey(2), B) * 0.2
    singles = [jax.tree.map(lambda x: x[b], s) for b in range(B)]
    for _ in range(5):
        s = step_b(s, jax.vmap(policy.apply)(w, s.obs))
        singles = [step_1(si, policy.apply(w[b], si.obs)) for b, si in enumerate(singles)]
    for b in range(B):
        np.testing.assert_allclose(s.phys.q[b], singles[b].phys.q, atol=2e-3)
        np.testing.assert_allclose(s.obs[b], singles[b].obs, atol=5e-3)


def test_same_key_same_episode_different_key_different_terrain():
    p = terrain.make(roughness=2.0)
    a, b, c = _reset(9, p), _reset(9, p), _reset(10, p)
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.ty, b.ty)
    assert not np.array_equal(np.asarray(a.ty), np.asarray(c.ty))


@pytest.mark.slow
def test_evaluate_matches_stepping_and_stops_early():
    """evaluate's returns equal summed step rewards; episodes end at falls or at the horizon."""
    p, r, horizon = 2, 2, 25
    w = policy.init(jax.random.PRNGKey(3), p) * 0.5
    legs = LEGS[:p]
    key = jax.random.PRNGKey(11)
    st = jax.jit(evaluate.episodes, static_argnums=(4, 5))(key, w, legs, terrain.flat(), r, horizon)
    assert st.ret.shape == (p, r) and st.length.shape == (p, r)
    assert int(st.length.max()) <= horizon
    np.testing.assert_array_equal(st.length < horizon, st.fell | st.finished)
    # replay one episode by hand with the same key layout: the default body's (the lightest
    # legs' episodes are chaotic enough for the batched and the single-walker programs' float32
    # round-off to part them within 25 steps)
    keys = jax.random.split(key, p * r).reshape(p, r, -1)
    s = step_1(jax.jit(env.init)(keys[0, 1], legs[0], terrain.flat()), jnp.zeros(4))  # the reset
    total = 0.0
    act = jax.jit(policy.apply)
    while not bool(s.done) and int(s.t) < horizon:
        s = step_1(s, act(w[0], s.obs))
        total += float(s.reward)
    assert int(s.t) == int(st.length[0, 1])
    np.testing.assert_allclose(st.ret[0, 1], total, rtol=1e-3, atol=1e-2)
    assert evaluate.make_eval_fn(r, horizon) is evaluate.make_eval_fn(r, horizon)  # jit-cache friendly
