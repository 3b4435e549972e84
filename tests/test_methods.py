"""The method and optimiser registries (``poetjax.methods.METHODS``, ``poetjax.optimizers.OPTIMIZERS``)
behind their protocols: every method x optimiser goes through init / one generation / checkpoint
round trip / the same generation again from the restored state, with the stand-in evaluation
(``poetjax.stand_in``) at the smoke preset's sizes, so no physics is compiled."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import checkpoint, ga, optimizers, seeds, stand_in, terrain
from poetjax.methods import METHODS, Method, MethodEntry, entry
from poetjax.run import presets


@pytest.mark.parametrize("optimizer", optimizers.NAMES)
@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_and_optimizer_init_step_checkpoint(tmp_path, method, optimizer):
    m = METHODS[method]
    assert isinstance(m, Method) and m.name == method
    opt = optimizers.OPTIMIZERS[optimizer]
    assert isinstance(opt, optimizers.Optimizer) and opt.name == optimizer
    cfg = presets.build_config(method, "smoke", optimizer=optimizer)
    assert optimizers.of(cfg)[0] is opt
    state = m.init(presets.method_key(method, 0), cfg)
    assert int(state.generation) == 0 and int(m.evaluations(state)) == 0
    def step(s):  # the next generation, dispatched by the method's schedule
        return m.step(s, cfg, stand_in.eval_fn, m.schedule(s, cfg))

    s1, metrics = m.step(state, cfg, stand_in.eval_fn, m.schedule(state, cfg))
    rec = m.to_json(s1, metrics)
    per_generation = opt.evaluations_per_generation(optimizers.of(cfg)[1])
    assert rec["generation"] == 1 and rec["evaluations"] == int(m.evaluations(s1)) >= per_generation
    assert int(metrics["nonfinite"]) == 0  # the stand-in's fitness is always finite
    assert m.lineage(s1)["method"] == method
    assert set(m.final_arrays(s1)) >= {"weights", "legs", "fitness", "env_features"}

    with checkpoint.Checkpointer(tmp_path, "fingerprint") as ck:
        ck.save(1, s1)
        restored = ck.restore(state, 1)
    chex.assert_trees_all_equal(jax.device_get(restored), jax.device_get(s1))
    a, ma = step(s1)
    b, mb = step(restored)
    chex.assert_trees_all_equal(a, b)
    chex.assert_trees_all_equal(ma, mb)
    assert int(a.generation) == 2


@pytest.mark.parametrize("optimizer", optimizers.NAMES)
def test_every_optimizer_counts_nonfinite_evaluations(optimizer):
    """One evaluation result type (``optimizers.Evaluation``: fitness, non-finite count): a NaN
    fitness is counted by the GA and by ES, and becomes -inf, never a survivor's fitness."""
    opt = optimizers.OPTIMIZERS[optimizer]
    ocfg = optimizers.of(presets.build_config("static", "smoke", optimizer=optimizer))[1]

    def nan_first(key, weights, legs, env):
        f = stand_in.eval_fn(key, weights, legs, env)
        return f.at[0].set(jnp.nan)

    ev = ga.eval_with_nonfinite(jax.random.key(0), jnp.zeros((3, 2720)), jnp.ones((3, 8)),
                                terrain.flat(), nan_first)
    assert isinstance(ev, optimizers.Evaluation) and int(ev.nonfinite) == 1
    state = opt.init(jax.random.key(1), ocfg)
    _, stats = opt.generation(jax.random.key(2), state, terrain.flat(), ocfg, nan_first)
    assert stats.nonfinite is not None and int(stats.nonfinite) >= 1  # one NaN per eval_fn call
    assert np.isfinite(float(stats.best_fitness))


def test_entries_are_found_by_name_entry_or_namespace():
    from poetjax import curricula, poet

    assert entry("poet") is entry(poet) is entry(METHODS["poet"]) is METHODS["poet"]
    assert entry(curricula.RRI).pop_axis == 0 and METHODS["poet"].pop_axis == 1
    assert METHODS["static"].schedule(None, presets.build_config("static", "smoke")) is None
    assert isinstance(METHODS["rri"], MethodEntry)
    with pytest.raises(ValueError, match=r"method = 'nsga' is invalid: must be one of"):
        entry("nsga")
    with pytest.raises(ValueError, match="mode = 'pmap' is invalid"):
        seeds.step("static", None, None, None, "pmap")


def test_in_memory_train_equals_the_run_program(tmp_path):
    """``poetjax.train`` without ``out`` (no files) returns the records a run program writes to
    metrics.jsonl (without their wall time), and its progress_fn sees each of them."""
    import poetjax
    from poetjax.run import train
    from runhelpers import records

    d = tmp_path / "run"
    train.main("rri", ["--preset", "smoke", "--evaluation", "stand-in", "--generations", "3",
                       "--out", str(d)])
    seen = []
    state, recs = poetjax.train("rri", overrides={"evaluation": "stand-in", "generations": 3},
                                progress_fn=lambda g, r: seen.append((g, r)))
    strip = [{k: v for k, v in r.items() if k != "step_seconds"} for r in recs]
    assert strip == records(d) and [g for g, _ in seen] == [1, 2, 3]
    assert [r for _, r in seen] == recs and int(state.generation) == 3