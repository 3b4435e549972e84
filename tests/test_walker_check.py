"""experiments.walker_check: the exported walker file and its fresh-episode figures."""

import json

import jax
import numpy as np
import pytest

from experiments import walker_check
from poetjax import env, evaluate, morphology, policy, render, terrain, walker


@pytest.mark.slow
def test_export_writes_the_walker_and_its_episodes(tmp_path):
    w = np.asarray(policy.init(jax.random.PRNGKey(4)) * 0.3, np.float32)
    src = tmp_path / "final_theta.npz"
    np.savez(src, poetjax_seed2=w)
    out = tmp_path / "walker.npz"
    res = walker_check.main([str(src), "--key", "poetjax_seed2", "--out", str(out), "--steps",
                             "30", "--rollouts", "2", "--seed", "3", "--box2d"])
    with np.load(out) as d:
        assert sorted(d.files) == ["legs", "weights"]
        np.testing.assert_array_equal(d["weights"], w)
        np.testing.assert_array_equal(d["legs"], morphology.DEFAULT_LEGS)
        assert d["weights"].dtype == np.float32 and d["legs"].shape == (8,)
    st = evaluate.episodes(jax.random.PRNGKey(3), w[None], morphology.DEFAULT_LEGS[None],
                           terrain.flat(), 2, 30)
    np.testing.assert_allclose(res["returns"], np.asarray(st.ret[0]), rtol=1e-6)
    assert res["lengths"] == np.asarray(st.length[0]).tolist()
    np.testing.assert_allclose(res["distance_rewards"], 130.0 / walker.SCALE * (
        np.asarray(st.final_x[0], np.float64) - terrain.START_X), rtol=1e-6)
    assert not res["meets_criterion"]  # 30 steps, 2 rollouts: never POET's criterion
    # the same controller in Box2D: gymnasium's episodes with seeds 3 and 4
    from experiments import box2d_walker as b2
    direct = b2.episodes(b2.controller_tasks([w, w], [3, 4], "flat", 30), processes=1)
    np.testing.assert_allclose(res["box2d"]["returns"], [e["ret"] for e in direct])
    assert res["box2d"]["lengths"] == [int(e["length"]) for e in direct]
    # episode 0 replayed step by step (render's program, 30 steps as test_render's): its return
    # as the check's, in parts
    e = res["episode0"]
    assert e["steps"] == res["lengths"][0]
    assert e["return"] == pytest.approx(res["returns"][0], abs=1e-3)
    assert e["distance"] - e["torque"] + e["angle"] + e["fall"] == pytest.approx(e["return"],
                                                                                 abs=1e-3)
    assert 0.0 < e["mean_action_magnitude"] <= 4.0 and e["torque"] > 0.0
    saved = json.loads(out.with_suffix(".json").read_text())
    assert saved["mean_return"] == pytest.approx(np.mean(res["returns"]))
    # the walker file reads back as a controller with its own legs
    w2, legs2 = walker_check.load_controller(out, None)
    np.testing.assert_array_equal(w2, w)
    np.testing.assert_array_equal(legs2, morphology.DEFAULT_LEGS)


def test_bad_inputs_name_what_is_wrong(tmp_path):
    src = tmp_path / "t.npz"
    np.savez(src, theta=np.zeros(10, np.float32))
    with pytest.raises(SystemExit, match="no array 'poetjax_seed0'.*theta"):
        walker_check.main([str(src), "--key", "poetjax_seed0", "--out", str(tmp_path / "w.npz")])
    with pytest.raises(SystemExit, match=r"shape \(10,\) is invalid: must be \(2720,\)"):
        walker_check.main([str(src), "--key", "theta", "--out", str(tmp_path / "w.npz")])
    np.savez(src, theta=np.zeros(2720, np.float32))
    with pytest.raises(SystemExit, match="outside the allowed range"):
        walker_check.main([str(src), "--key", "theta", "--legs", "8,34,6.4,34,8,34,6.4,99",
                           "--out", str(tmp_path / "w.npz")])
    with pytest.raises(SystemExit):
        walker_check.parse([str(src), "--out", str(tmp_path / "w.txt")])


def _rollout(x, angle, action, reward_fall_at=None):
    """A recorded episode (no physics) whose rewards follow env's law: shaping change minus the
    torque cost, or FALL_REWARD on a fall step; done from the last step on."""
    t = len(x) - 1
    q = np.zeros((t + 1, 7))
    q[:, 0], q[:, 2] = x, angle
    shaping = 130.0 * q[:, 0] / walker.SCALE - 5.0 * np.abs(q[:, 2])
    mag = np.clip(np.abs(action), 0.0, 1.0).sum(-1)
    reward = np.concatenate([[0.0], np.diff(shaping) - env.TORQUE_COST * mag[1:]])
    if reward_fall_at is not None:
        reward[reward_fall_at] = env.FALL_REWARD
    done = np.zeros(t + 1, bool)
    done[-1] = True
    return render.Rollout(q=q, reward=reward, ret=np.cumsum(reward), done=done,
                          tx=np.zeros(2), ty=np.zeros(2), legs=morphology.DEFAULT_LEGS,
                          action=action)


def test_return_parts_add_up_to_the_return_with_and_without_a_fall():
    x = np.array([4.7, 4.8, 5.0, 5.3, 5.7])
    angle = np.array([0.0, 0.05, -0.1, 0.2, 0.4])
    action = np.array([[0.0] * 4, [2.0, -0.5, 0.1, 0.0], [1.0, 1.0, -1.0, 3.0],
                       [0.2, 0.2, 0.2, 0.2], [-7.0, 0.0, 0.0, 0.5]])
    walked = walker_check.return_parts(_rollout(x, angle, action))
    assert walked["steps"] == 4 and walked["fall"] == 0.0
    assert walked["distance"] == pytest.approx(130.0 * 1.0 / walker.SCALE)
    assert walked["angle"] == pytest.approx(-5.0 * 0.4)
    assert walked["torque"] == pytest.approx(env.TORQUE_COST * (1.6 + 4.0 + 0.8 + 1.5))
    assert walked["mean_action_magnitude"] == pytest.approx((1.6 + 4.0 + 0.8 + 1.5) / 4)
    assert walked["speed_m_s"] == pytest.approx(1.0 * walker.FPS / 4)
    assert walked["distance"] - walked["torque"] + walked["angle"] == pytest.approx(
        walked["return"])
    # a fall on the last step pays FALL_REWARD only: distance, angle and torque stop before it
    fell = walker_check.return_parts(_rollout(x, angle, action, reward_fall_at=4))
    assert fell["fall"] == env.FALL_REWARD and fell["steps"] == 4
    assert fell["distance"] == pytest.approx(130.0 * 0.6 / walker.SCALE)
    assert fell["angle"] == pytest.approx(-5.0 * 0.2)
    assert fell["torque"] == pytest.approx(env.TORQUE_COST * (1.6 + 4.0 + 0.8))
    assert fell["distance"] - fell["torque"] + fell["angle"] + fell["fall"] == pytest.approx(
        fell["return"])
