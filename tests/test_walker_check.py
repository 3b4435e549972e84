"""experiments.walker_check: the exported walker file and its fresh-episode figures."""

import json

import jax
import numpy as np
import pytest

from experiments import walker_check
from poetjax import evaluate, morphology, policy, terrain


@pytest.mark.slow
def test_export_writes_the_walker_and_its_episodes(tmp_path):
    w = np.asarray(policy.init(jax.random.PRNGKey(4)) * 0.3, np.float32)
    src = tmp_path / "final_theta.npz"
    np.savez(src, poetjax_seed2=w)
    out = tmp_path / "walker.npz"
    res = walker_check.main([str(src), "--key", "poetjax_seed2", "--out", str(out), "--steps",
                             "20", "--rollouts", "2", "--seed", "3", "--box2d"])
    with np.load(out) as d:
        assert sorted(d.files) == ["legs", "weights"]
        np.testing.assert_array_equal(d["weights"], w)
        np.testing.assert_array_equal(d["legs"], morphology.DEFAULT_LEGS)
        assert d["weights"].dtype == np.float32 and d["legs"].shape == (8,)
    st = evaluate.episodes(jax.random.PRNGKey(3), w[None], morphology.DEFAULT_LEGS[None],
                           terrain.flat(), 2, 20)
    np.testing.assert_allclose(res["returns"], np.asarray(st.ret[0]), rtol=1e-6)
    assert res["lengths"] == np.asarray(st.length[0]).tolist()
    assert not res["meets_criterion"]  # 20 steps, 2 rollouts: never POET's criterion
    # the same controller in Box2D: gymnasium's episodes with seeds 3 and 4
    from experiments import box2d_walker as b2
    direct = b2.episodes(b2.controller_tasks([w, w], [3, 4], "flat", 20), processes=1)
    np.testing.assert_allclose(res["box2d"]["returns"], [e["ret"] for e in direct])
    assert res["box2d"]["lengths"] == [int(e["length"]) for e in direct]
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
