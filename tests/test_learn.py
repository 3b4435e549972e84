"""The learning program's pieces (experiments.learn, experiments.es_numpy): the numpy ES update is
poetjax.es's, the two sides share noise and start, and a run resumes where it stopped."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import es_numpy, learn
from poetjax import es


def _cfg(**kw):
    return es.ESConfig(antithetic_pairs=4, sigma=0.1, learning_rate=0.01, **kw)


@pytest.mark.parametrize("kw", [{}, {"lr_decay": 1.0, "sigma_decay": 1.0, "weight_decay": 0.0}])
def test_numpy_es_update_equals_poetjax_es(kw):
    cfg = _cfg(**kw)
    k = cfg.antithetic_pairs
    st = es.init(jax.random.PRNGKey(0), cfg)
    ns = es_numpy.NumpyES.from_weights(np.asarray(st.weights[0]))
    rng = np.random.default_rng(0)
    for g in range(6):
        key = jax.random.PRNGKey(100 + g)
        f = rng.normal(size=2 * k + 1).astype(np.float32)
        f[3] = f[5]  # a tie: ranked in index order on both sides
        if g == 2:
            f[1] = np.nan  # NaN ranks last on both sides
        k_noise, _ = jax.random.split(key)
        eps = np.asarray(es.antithetic(k_noise, k, es.sigma_at(cfg, st.step))[0])
        rows = es_numpy.perturbations(ns.theta, eps, es_numpy.sigma_at(cfg, ns.step))
        seen = {}

        def eval_fn(key, w, legs, env_params):
            seen["rows"] = np.asarray(w)
            return jnp.asarray(f)

        st, stats = es.generation(key, st, None, cfg, eval_fn)
        ns = es_numpy.update(ns, eps, f[:2 * k], cfg)
        # the same 2K + 1 rows are evaluated; the mean controller is the last
        np.testing.assert_allclose(rows, seen["rows"], rtol=0, atol=1e-7)
        # the same ranks (XLA may divide by multiplying with a reciprocal: 1 ulp)
        r_np, r_jx = es_numpy.centered_ranks(f[:2 * k]), np.asarray(es.centered_ranks(f[:2 * k]))
        np.testing.assert_array_equal(np.argsort(r_np, kind="stable"),
                                      np.argsort(r_jx, kind="stable"))
        np.testing.assert_allclose(r_np, r_jx, rtol=0, atol=3e-8)
        adam = st.opt_state[1][0]
        np.testing.assert_allclose(ns.theta, np.asarray(st.weights[0]), rtol=0, atol=1e-7)
        np.testing.assert_allclose(ns.mu, np.asarray(adam.mu[0]), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(ns.nu, np.asarray(adam.nu[0]), rtol=1e-5, atol=1e-9)
        assert ns.count == int(adam.count) and ns.step == int(st.step)
        assert np.isclose(es_numpy.sigma_at(cfg, ns.step), float(es.sigma_at(cfg, st.step)),
                          rtol=1e-6)
    assert np.abs(ns.theta - np.asarray(es.init(jax.random.PRNGKey(0), cfg).weights[0])).max() > 0.01
    with pytest.raises(ValueError, match="fitness"):
        es_numpy.update(ns, eps, f, cfg)


def test_both_sides_start_from_the_same_controller():
    cfg = _cfg()
    p = learn.PoetjaxSide(cfg, rollouts=1, horizon=10)
    g = learn.GymnasiumSide(cfg, rollouts=1, horizon=10, pool=None)
    np.testing.assert_array_equal(p.theta(p.init(3)), g.theta(g.init(3)))
    assert not np.array_equal(p.theta(p.init(3)), p.theta(p.init(4)))
    # the poetjax ES state survives its save/load round trip exactly
    st = p.init(3)
    back = p.load(p.save(st))
    for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _run(out, gens, resume=False):
    args = ["--out", str(out), "--seeds", "0", "--generations", str(gens), "--pairs", "2",
            "--horizon", "30", "--sides", "gymnasium", "--processes", "1"]
    return learn.main(args + (["--resume"] if resume else []))


def test_resumed_run_equals_uninterrupted_run(tmp_path):
    whole = _run(tmp_path / "whole", 3)
    _run(tmp_path / "split", 1)
    with pytest.raises(SystemExit, match="--resume"):
        _run(tmp_path / "split", 3)
    split = _run(tmp_path / "split", 3, resume=True)
    hw, hs = whole["history"]["0"]["gymnasium"], split["history"]["0"]["gymnasium"]
    for k in ("theta_return", "pop_best", "pop_mean", "episodes", "env_steps"):
        assert hw[k] == hs[k], k
    assert hw["episodes"] == [5, 10, 15]  # (2K + 1) rows x 1 rollout per generation
    saved = json.loads((tmp_path / "split" / "learn.json").read_text())
    assert saved["summary"]["0"]["gymnasium"]["generations"] == 3
    assert (tmp_path / "split" / "learn.png").stat().st_size > 10_000
    with pytest.raises(SystemExit, match="different settings"):
        learn.main(["--out", str(tmp_path / "split"), "--seeds", "0", "--generations", "4",
                    "--pairs", "3", "--horizon", "30", "--sides", "gymnasium", "--processes", "1",
                    "--resume"])

    # --report runs nothing: an unfinished run (1 of 3 generations) reported with its own
    # settings, whatever the command line says; a folder without a run is refused
    _run(tmp_path / "part", 1)
    rep = learn.main(["--out", str(tmp_path / "part"), "--seeds", "0,1", "--pairs", "7",
                      "--sides", "gymnasium", "--report"])
    assert rep["config"]["pairs"] == 2 and rep["config"]["report_only"] is True
    assert list(rep["history"]) == ["0"]  # seed 1 has no state: left out
    assert rep["history"]["0"]["gymnasium"]["theta_return"] == hw["theta_return"][:1]
    assert rep["config"]["generations"] == 1
    with pytest.raises(SystemExit, match="holds no run"):
        learn.main(["--out", str(tmp_path / "none"), "--report"])


def test_bad_arguments_name_the_flag(capsys):
    for args, flag in ((["--seeds", "a"], "--seeds"), (["--horizon", "2000"], "--horizon"),
                       (["--sides", "mujoco"], "--sides"), (["--pairs", "0"], "--pairs"),
                       (["--sigma", "-1"], "sigma"), (["--fall-penalty", "-1"], "--fall-penalty")):
        with pytest.raises(SystemExit):
            learn.parse(["--out", "/tmp/unused"] + args)
        assert flag in capsys.readouterr().err


def test_parity_rule():
    s = lambda p, g: {"poetjax": {"final_mean_controller": p},
                      "gymnasium": {"final_mean_controller": g}}
    assert learn.parity_check({0: s(5.0, 12.0)})["met"]  # both below 50: within 10 points
    assert not learn.parity_check({0: s(-100.0, 8.0)})["met"]
    assert learn.parity_check({0: s(220.0, 250.0), 1: s(210.0, 240.0), 2: s(0.0, 260.0)})["met"]
    assert not learn.parity_check({0: s(150.0, 250.0)})["met"]
    unequal = {0: s(220.0, 250.0), 1: s(0.0, 260.0)}
    unequal[1]["gymnasium"]["generations"], unequal[1]["poetjax"]["generations"] = 3, 9
    assert learn.parity_check(unequal)["seeds"] == [0] and learn.parity_check(unequal)["met"]
    assert learn.parity_check({1: unequal[1]})["met"] is None  # no seed with equal generations


def test_training_fitness_and_configs_written_before_a_setting(tmp_path):
    ret, fell = np.array([-77.0, -7.0, -100.0]), np.array([True, False, True])
    np.testing.assert_array_equal(learn.training_fitness(ret, fell, 100.0), ret)
    # a fall costs 10: after 23 points of progress (return -77) it ranks above standing (-7), a
    # fall at once (-100) does not
    np.testing.assert_array_equal(learn.training_fitness(ret, fell, 10.0), [13.0, -7.0, -10.0])
    out = tmp_path / "old"
    _run(out, 1)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["fall_penalty"] == 100.0
    del cfg["fall_penalty"]  # a run made before --fall-penalty existed, with a poetjax device count
    (out / "config.json").write_text(json.dumps({**cfg, "devices": 2}))
    with pytest.raises(SystemExit, match="fall_penalty"):
        learn.main(["--out", str(out), "--seeds", "0", "--generations", "2", "--pairs", "2",
                    "--horizon", "30", "--sides", "gymnasium", "--processes", "1", "--resume",
                    "--fall-penalty", "10"])
    _run(out, 2, resume=True)  # its missing setting meant 100, the return
    saved = json.loads((out / "config.json").read_text())
    assert saved["fall_penalty"] == 100.0 and saved["devices"] == 2  # the other side's count kept
