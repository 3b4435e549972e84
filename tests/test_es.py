"""Tests of poetjax.es (OpenAI-ES on the controller, fixed body) and of POET / Static / RRI with it.

Toy objectives except ``test_learns_on_flat_ground`` (real physics, cached compilation). The GA
paths are covered, unchanged, by test_ga / test_poet / test_curricula / test_checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import signal
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from poetjax.run import presets, train
from poetjax.stand_in import fake_eval_fn
from poetjax import (checkpoint, curricula, es, morphology, optimizers, poet, policy, runfiles,
                     terrain)
from runhelpers import kill_at, records, restored_pair, subprocess_env

ROOT = Path(__file__).resolve().parents[1]
K = 8
CFG = es.ESConfig(antithetic_pairs=K)
W = policy.NUM_WEIGHTS
TARGET = jnp.linspace(-1.0, 1.0, W, dtype=jnp.float32)


def toy_eval(key, weights, legs, env):
    """Smooth, noise-free: -mean squared distance of the weights to TARGET."""
    return -jnp.mean((weights - TARGET) ** 2, axis=-1)


def _assert_equal(a, b):
    """Same tree structure, shapes, dtypes and bits."""
    chex.assert_trees_all_equal(a, b, strict=True)


# ------------------------------------------------------------------------------------------- config


def test_config_defaults_validation_and_legs():
    c = es.ESConfig()
    assert (c.antithetic_pairs, c.population, c.sigma, c.learning_rate) == (256, 512, 0.1, 0.01)
    assert (c.weight_decay, c.sigma_decay, c.sigma_limit, c.lr_decay, c.lr_limit) == (
        0.01, 0.999, 0.01, 0.9999, 0.001)
    assert hash(c) == hash(es.ESConfig())
    np.testing.assert_array_equal(c.body, morphology.DEFAULT_LEGS)
    legs = [10.0, 30.0, 5.0, 30.0, 10.0, 30.0, 5.0, 30.0]
    d = es.ESConfig(legs=legs)  # a list, as read back from config.json
    assert d.legs == tuple(legs) and hash(d) == hash(es.ESConfig(legs=tuple(legs)))
    assert runfiles.config_from_dict(es.ESConfig, runfiles.config_to_dict(d)) == d
    for field, value in [("antithetic_pairs", 0), ("sigma", 0.0), ("learning_rate", -1.0),
                         ("sigma_decay", 1.5), ("sigma_limit", 0.5), ("weight_decay", -0.1),
                         ("reset_on_transfer", 1)]:
        with pytest.raises(ValueError, match=f"ESConfig.{field}"):
            es.ESConfig(**{field: value})
    with pytest.raises(ValueError, match="ESConfig.legs.*outside"):
        es.ESConfig(legs=[100.0] * 8)
    with pytest.raises(ValueError, match="POETConfig.optimizer"):
        poet.POETConfig(optimizer="cmaes")
    with pytest.raises(ValueError, match="StaticConfig.es"):
        curricula.StaticConfig(es=None)
    assert poet.POETConfig().optimizer == curricula.RRIConfig().optimizer == "ga"
    np.testing.assert_allclose(es.sigma_at(c, 0), 0.1)
    np.testing.assert_allclose(es.sigma_at(c, 1), 0.0999, rtol=1e-6)
    np.testing.assert_allclose(es.sigma_at(c, 100_000), 0.01)
    np.testing.assert_allclose(es.learning_rate_at(c, 10), 0.01 * 0.9999 ** 10, rtol=1e-6)
    np.testing.assert_allclose(es.learning_rate_at(c, 10 ** 6), 0.001)


# ------------------------------------------------------------------------------------------- pieces


def test_antithetic_pairs_are_exact_negatives():
    eps, off = jax.jit(es.antithetic, static_argnums=1)(jax.random.key(0), K, 0.1)
    assert eps.shape == (K, W) and off.shape == (2 * K, W)
    np.testing.assert_array_equal(off[K:], -off[:K])
    np.testing.assert_allclose(off[:K], 0.1 * eps, rtol=1e-6)
    assert abs(float(eps.std()) - 1.0) < 0.02 and abs(float(eps.mean())) < 0.02

    # inside a generation: one eval_fn call on [theta + sigma eps, theta - sigma eps, theta]
    seen = []

    def recording_eval(key, weights, legs, env):
        jax.debug.callback(lambda w, l: seen.append((np.asarray(w), np.asarray(l))), weights, legs)
        return toy_eval(key, weights, legs, env)

    st = es.init(jax.random.key(1), CFG)
    jax.block_until_ready(es.make_generation(CFG, recording_eval)(jax.random.key(2), st, None))
    jax.effects_barrier()
    assert len(seen) == 1
    rows, legs = seen[0]
    theta = np.asarray(st.weights[0])
    assert rows.shape == (2 * K + 1, W) and legs.shape == (2 * K + 1, 8)
    np.testing.assert_array_equal(rows[2 * K], theta)
    np.testing.assert_allclose(rows[K:2 * K] - theta, -(rows[:K] - theta), atol=1e-6)
    np.testing.assert_array_equal(legs, np.tile(morphology.DEFAULT_LEGS, (2 * K + 1, 1)))


@pytest.mark.parametrize("n", [2, 16, 513])
def test_centered_ranks_in_range_sum_zero_order_preserving(n):
    x = jax.random.normal(jax.random.key(n), (n,))
    if n > 2:
        x = x.at[3].set(x[5]).at[7].set(jnp.nan)  # a tie and a NaN
    r = np.asarray(jax.jit(es.centered_ranks)(x))
    assert r.dtype == np.float32 and r.min() == -0.5 and r.max() == 0.5
    assert abs(float(r.sum())) < 1e-4
    np.testing.assert_allclose(np.sort(r), np.linspace(-0.5, 0.5, n), atol=1e-6)
    xc = np.where(np.isnan(x), -np.inf, x)
    assert np.all(np.diff(r[np.argsort(xc, kind="stable")]) > 0)  # monotone in x
    if n > 2:
        assert r[7] == -0.5  # NaN ranks last
    assert float(es.centered_ranks(jnp.ones((1,)))[0]) == 0.0


def test_step_moves_uphill_on_a_smooth_objective():
    cfg = es.ESConfig(antithetic_pairs=64)
    st = es.init(jax.random.key(3), cfg)
    theta = st.weights[0]
    gen = es.make_generation(cfg, toy_eval)
    new, stats = gen(jax.random.key(4), st, None)
    true_grad = TARGET - theta  # ascent direction of -|w - T|^2 (up to a factor)
    step = new.weights[0] - theta
    cos = float(step @ true_grad / (jnp.linalg.norm(step) * jnp.linalg.norm(true_grad)))
    assert cos > 0.05, cos  # measured 0.10 (K = 64 in 2720 dimensions)
    f0 = float(toy_eval(None, st.weights, None, None)[0])
    f1 = float(toy_eval(None, new.weights, None, None)[0])
    assert f1 > f0
    assert float(stats.best_fitness) == f0  # the mean, evaluated before the update
    assert int(stats.evaluations) == 2 * 64 + 1 and int(new.step) == 1
    # and keeps climbing
    key = jax.random.key(5)
    for _ in range(30):
        key, sub = jax.random.split(key)
        new, stats = gen(sub, new, None)
    f31 = float(toy_eval(None, new.weights, None, None)[0])
    assert f31 > f0 + 0.03, (f0, f1, f31)  # measured -0.341 -> -0.340 (1 step) -> -0.296


def test_generation_state_stats_vmap_and_reset():
    gen = es.make_generation(CFG, toy_eval)
    st = es.init(jax.random.key(6), CFG)
    assert st.weights.shape == (1, W) and st.legs.shape == (1, 8) and st.fitness.shape == (1,)
    assert float(st.fitness[0]) == -np.inf and st.size == 1
    np.testing.assert_allclose(float(st.weights.std()), CFG.init_std, rtol=0.05)
    new, s = gen(jax.random.key(7), st, None)
    assert float(new.fitness[0]) == float(s.best_fitness)
    assert int(s.evaluations) == 2 * K + 1 and float(s.diversity) == 0.0
    np.testing.assert_array_equal(s.best_weights, st.weights[0])
    np.testing.assert_array_equal(s.best_legs, morphology.DEFAULT_LEGS)
    adam = new.opt_state[1][0]
    assert isinstance(adam, optax.ScaleByAdamState) and int(adam.count) == 1
    # deterministic, and vmappable over a pair axis (POET)
    _assert_equal(gen(jax.random.key(7), st, None), (new, s))
    keys = jax.random.split(jax.random.key(8), 3)
    sts = jax.vmap(lambda k: es.init(k, CFG))(jax.random.split(jax.random.key(9), 3))
    vnew, vs = jax.jit(jax.vmap(lambda k, p: es.generation(k, p, None, CFG, toy_eval)))(keys, sts)
    for i in range(3):
        ni, si = gen(keys[i], jax.tree.map(lambda x: x[i], sts), None)
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[i], (vnew, vs)), (ni, si),
                                    rtol=1e-5, atol=1e-6)
    # reset: fresh optimiser, same agent
    r = es.reset(new, CFG)
    _assert_equal(r.opt_state, st.opt_state)
    assert int(r.step) == 0
    np.testing.assert_array_equal(r.weights, new.weights)
    assert es.reset(new, dataclasses.replace(CFG, reset_on_transfer=False)) is new
    # score: the mean's fresh fitness, one evaluation
    sc, n = es.score(jax.random.key(0), new, None, toy_eval)
    assert int(n) == 1 and float(sc) == float(toy_eval(None, new.weights, None, None)[0])
    # NaN counts as -inf
    nan_eval = lambda k, w, l, e: jnp.full((w.shape[0],), jnp.nan)  # noqa: E731
    _, s_nan = es.make_generation(CFG, nan_eval)(jax.random.key(1), st, None)
    assert float(s_nan.best_fitness) == -np.inf


# --------------------------------------------------------------------------------- POET/Static/RRI


COUNT = {"rows": 0}


def _count(rows, real):
    if bool(real):
        COUNT["rows"] += rows


def counting_eval(key, weights, legs, env):
    """The stand-in fitness (poetjax.stand_in); counts rows of calls on real pairs: padding slots hold an
    environment with every presence flag False (every real POET environment has roughness present)
    and an agent with all-zero weights (its perturbations are not zero, but its environment is)."""
    real = env.has_roughness & jnp.any(weights != 0)
    jax.debug.callback(functools.partial(_count, weights.shape[0]), real)
    return fake_eval_fn(key, weights, legs, env)


def test_poet_with_es_counts_evaluations_and_resets_copied_agents():
    cfg = presets.build_config("poet", "smoke", optimizer="es")
    assert cfg.optimizer == "es" and cfg.es.antithetic_pairs == presets.ES_PAIRS["smoke"] == K
    assert cfg.budget is None and cfg.score_k == 1
    assert cfg.archive_bound(presets.GENERATIONS["smoke"]) == 1 + 2 * (16 // 4)
    capped = dataclasses.replace(cfg, budget=1500)  # 1500 // 17 + 1 = 89 generations at most
    assert capped.archive_bound() == capped.archive_bound(1000) == 1 + 2 * (89 // 4)
    assert capped.archive_bound(16) == 1 + 2 * (16 // 4)
    with pytest.raises(ValueError, match="neither a generation limit nor a budget"):
        cfg.archive_bound()
    opt, ocfg = optimizers.of(cfg)
    assert opt is optimizers.ES and ocfg is cfg.es
    st = poet.init(jax.random.PRNGKey(0), cfg)
    assert isinstance(st.pop, es.ESState) and st.pop.weights.shape == (cfg.max_pairs, 1, W)
    transfers = creations = 0
    for _ in range(10):
        jax.effects_barrier()
        before = COUNT["rows"]
        n_before = int(poet.evaluations(st))
        st, m = poet.step(st, cfg, counting_eval)
        jax.effects_barrier()
        assert int(poet.evaluations(st)) - n_before == COUNT["rows"] - before
        n = int(m["active_pairs"])
        transfers += bool(m["did_transfer"])
        creations += int(m["admitted"])
    assert transfers >= 3 and creations >= 1
    assert int(st.evals_train) % 17 == 0
    act = np.asarray(st.active)
    # a pair admitted at the last creation (generation 8) holds a copy with a fresh optimiser that
    # then trained for 2 generations (gens 8, 9): at most 2 updates since its reset
    assert np.all(np.asarray(st.pop.step)[act] <= 10)
    assert int(np.asarray(st.pop.step)[act].min()) <= 2
    arrays = poet.final_arrays(st)
    assert arrays["weights"].shape == (n, 1, W) and arrays["legs"].shape == (n, 1, 8)
    np.testing.assert_array_equal(arrays["legs"][:, 0], np.tile(morphology.DEFAULT_LEGS, (n, 1)))
    json.dumps(poet.to_json(st, m), allow_nan=False)


def test_static_and_rri_with_es():
    scfg = dataclasses.replace(curricula.StaticConfig(budget=100), optimizer="es", es=CFG)
    st = curricula.Static.init(jax.random.PRNGKey(1), scfg)
    for _ in range(3):
        st, m = curricula.Static.step(st, scfg, fake_eval_fn)
    assert int(curricula.Static.evaluations(st)) == 3 * (2 * K + 1)
    assert float(m["diversity"]) == 0.0
    np.testing.assert_array_equal(m["best_legs"], morphology.DEFAULT_LEGS)
    json.dumps(curricula.Static.to_json(st, m), allow_nan=False)

    # RRI hardens on the mean's fitness: a constant 200 is >= the threshold 150 in every feature env
    rcfg = dataclasses.replace(curricula.RRIConfig(block=1, budget=10_000), optimizer="es", es=CFG)
    const = lambda k, w, l, e: jnp.full((w.shape[0],), 200.0)  # noqa: E731
    rs = curricula.RRI.init(jax.random.PRNGKey(2), rcfg)
    for _ in range(5):
        rs, m = curricula.RRI.step(rs, rcfg, const)
    np.testing.assert_array_equal(rs.hardenings, [0, 1, 1, 1, 1])
    assert int(rs.evals_train) == 5 * 17
    assert curricula.RRI.final_arrays(rs)["weights"].shape == (1, W)


def test_optax_state_round_trips_through_orbax(tmp_path):
    gen = es.make_generation(CFG, toy_eval)
    st = es.init(jax.random.PRNGKey(10), CFG)
    for i in range(3):
        st, _ = gen(jax.random.PRNGKey(i), st, None)
    with checkpoint.Checkpointer(tmp_path / "es", "0" * 64) as ck:
        ck.save(3, st)
        back = ck.restore(es.init(jax.random.PRNGKey(0), CFG))
    _assert_equal(back, st)
    assert isinstance(back, es.ESState)
    assert isinstance(back.opt_state[1][0], optax.ScaleByAdamState)
    assert int(back.opt_state[1][0].count) == 3
    # continuing from the restored state is bit-identical
    _assert_equal(gen(jax.random.PRNGKey(9), back, None), gen(jax.random.PRNGKey(9), st, None))
    # a whole POET state with ES agents
    cfg = presets.build_config("poet", "smoke", optimizer="es")
    ps = poet.init(jax.random.PRNGKey(1), cfg)
    for _ in range(5):
        ps, _ = poet.step(ps, cfg, fake_eval_fn)
    with checkpoint.Checkpointer(tmp_path / "poet", "0" * 64) as ck:
        ck.save(5, ps)
        _assert_equal(ck.restore(poet.init(jax.random.PRNGKey(0), cfg)), ps)
        ga_template = poet.init(jax.random.PRNGKey(0), presets.build_config("poet", "smoke"))
        with pytest.raises(checkpoint.CheckpointError, match="layout"):
            ck.restore(ga_template)


# ----------------------------------------------------------------------------- runner kill/resume


def _cmd(*args):
    return [sys.executable, "-m", "experiments.poet", "--preset", "smoke", "--evaluation", "stand-in",
            "--optimizer", "es", "--generations", "12", "--checkpoint-every", "3", *args]


@pytest.mark.slow
def test_es_run_killed_and_resumed_is_bit_identical(tmp_path, tmp_path_factory):
    env = subprocess_env(tmp_path_factory)
    ref, run = tmp_path / "ref", tmp_path / "run"
    train.main("poet", _cmd("--out", str(ref))[3:])  # the uninterrupted reference, in-process
    saved = runfiles.read_config(ref)
    assert saved["config"]["optimizer"] == "es" and saved["config"]["es"]["antithetic_pairs"] == K

    rc = kill_at(_cmd("--out", str(run), "--step-delay", "0.2"), "checkpoint saved: generation 6",
                 env)
    assert rc == -signal.SIGKILL
    assert 6 <= len((run / "metrics.jsonl").read_text().splitlines()) < 12

    with pytest.raises(SystemExit, match=r"config\.optimizer: saved 'es', requested 'ga'"):
        train.main("poet", ["--resume", str(run), "--optimizer", "ga"])
    out = subprocess.run([sys.executable, "-m", "experiments.poet", "--resume", str(run)],
                         cwd=ROOT, env=env, check=True, capture_output=True, text=True, timeout=300)
    assert "resumed" in out.stdout

    assert records(run) == records(ref)
    assert [r["generation"] for r in records(run)] == list(range(1, 13))
    a, b = np.load(run / "final_population.npz"), np.load(ref / "final_population.npz")
    for k in b.files:
        np.testing.assert_array_equal(a[k], b[k])
    s_run, s_ref = restored_pair(run, ref, 12)
    assert int(s_run.archive.count) > 1 and int(s_ref.pop.opt_state[1][0].count.max()) > 0


# ----------------------------------------------------------------------------- real physics


@pytest.mark.slow
@pytest.mark.optimized  # a learning run: long programs, a bar measured on optimised code
def test_learns_on_flat_ground():
    """ES with K = 8 (17 evaluations of 4 rollouts x 100 steps per generation) on flat ground,
    two seeds.

    lr 0.03 (not POET's 0.01, meant for hundreds of 512-perturbation steps) so that 30 steps show
    it. Measured (2-core CPU, the impulse-form PGS: c638491's physics, other round-off): the
    perturbations' mean fitness (the Gaussian-smoothed objective ES climbs), last 5 generations
    minus first 5, seeds 0-5: +14.8, +14.0, +5.2, +10.7, +32.1, +6.7 (c638491's row-form PGS:
    +21.7, +18.3, +1.2, -7.0, +27.9, +4.1; a single short run is seed-sensitive, hence the
    average over seeds 0 and 1, +14.4 there; an ES that does not climb averages about 0).
    The mean's own fitness flips between standing (about -10) and falling (below -100) from one
    generation to the next at K = 8: over the last 5, seed 0's was -108.7, -109.4, -108.8, -64.4,
    -7.7 (mean -79.8), seeds 1-5 averaged -5.8 to -16.1; so it must stand at least once in the
    last 5 (> -40), not on average. At d20f02c's physics seeds 0 and 3 gave gains +54.6 / +33.8.
    With the two blow-up fixes (4b54562) seeds 0 and 1 gain +21.8 / +0.5 (average +11.2), so the
    bar is about half that: > 5.5.
    """
    from poetjax import evaluate

    cfg = es.ESConfig(antithetic_pairs=K, learning_rate=0.03)
    gen = es.make_generation(cfg, evaluate.make_eval_fn(rollouts=4, max_steps=100))
    gains = []
    for seed in (0, 1):
        st = es.init(jax.random.PRNGKey(seed), cfg)
        key = jax.random.PRNGKey(100 + seed)
        pert, mean = [], []
        for _ in range(31):
            key, sub = jax.random.split(key)
            st, s = gen(sub, st, terrain.flat())
            pert.append(float(s.mean_fitness))
            mean.append(float(s.best_fitness))
        pert, mean = np.array(pert), np.array(mean)
        assert np.all(np.isfinite(pert))
        assert mean[-5:].max() > -40.0, np.round(mean, 1)
        gains.append(pert[-5:].mean() - pert[:5].mean())
    assert np.mean(gains) > 5.5, gains
