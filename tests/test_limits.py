"""How long a run is and what it draws: generations govern every preset (no shared evaluation
budget), ``--budget`` is an optional cap, methods of one seed are independent. Stand-in evaluation
(``--fake-eval``) throughout, so no physics runs."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from runhelpers import assert_same_files, records

from poetjax import stand_in
from poetjax.run import presets, train
from poetjax import curricula
from poetjax.methods import METHODS
from poetjax.analysis import history


def _run(method, out, *flags):
    train.main(method, ["--evaluation", "stand-in", "--out", str(out), *flags])
    return json.loads((out / "config.json").read_text())


@pytest.mark.parametrize("preset", ["paper", "quick"])
def test_poet_generations_govern_paper_and_quick(tmp_path, preset):
    """`python -m experiments.poet --preset P --generations 3 --out X` (P = paper, quick): the run's
    config says generations govern, there is no evaluation cap, the run ends at generation 3, and
    every evaluation is still counted by kind."""
    out = tmp_path / preset
    conf = _run("poet", out, "--preset", preset, "--generations", "3")
    assert conf["run"]["limit"] == "generations"
    assert conf["config"]["budget"] is None and conf["options"]["generations"] == 3
    recs = records(out)
    assert [r["generation"] for r in recs] == [1, 2, 3]
    pop = presets.build_config("poet", preset).ga.pop_size
    for r in recs:  # one pair, no transfer before generation 5: training only, 2P per generation
        assert r["evaluations_by_kind"] == {"training": 2 * pop * r["generation"], "transfer": 0,
                                            "mc": 0}
        assert r["evaluations"] == sum(r["evaluations_by_kind"].values())
    assert presets.GENERATIONS["paper"] == 1000  # the default length of a paper run


def test_cpu_preset_is_the_papers_ga_with_restricted_tournament_replacement():
    """The cpu preset keeps the paper's GA but for its survivor selection: the original code's
    restricted tournament replacement (window 20); the paper preset keeps deterministic
    crowding. Every method of a preset shares one GA."""
    import dataclasses

    from poetjax import ga

    for method in ("static", "rri", "poet"):
        cpu, paper = (presets.build_config(method, p).ga for p in ("cpu", "paper"))
        assert paper == ga.GAConfig() and paper.crowding == "deterministic"
        assert (cpu.crowding, cpu.rtr_window) == ("rtr", 20)
        assert dataclasses.replace(cpu, crowding="deterministic") == paper


@pytest.mark.slow
def test_quick_poet_and_static_end_at_the_same_generation(tmp_path):
    """No --generations: every method of a preset runs the preset's generations, POET too (its
    transfers and minimal-criterion checks no longer shorten it)."""
    g = presets.GENERATIONS["quick"]
    ends = {}
    for method in ("poet", "static"):
        conf = _run(method, tmp_path / method, "--preset", "quick")
        assert conf["run"]["limit"] == "generations" and conf["options"]["generations"] == g
        ends[method] = records(tmp_path / method)[-1]
    assert ends["poet"]["generation"] == ends["static"]["generation"] == g
    assert ends["static"]["evaluations"] == 2 * 32 * g
    kinds = ends["poet"]["evaluations_by_kind"]
    assert kinds["training"] >= 2 * 32 * g and kinds["transfer"] > 0
    assert ends["poet"]["evaluations"] == sum(kinds.values())


def test_budget_is_an_optional_cap_and_generations_extend_on_resume(tmp_path):
    # --budget: a cap, whichever limit comes first ends the run
    conf = _run("poet", tmp_path / "capped", "--preset", "smoke", "--budget", "300")
    assert conf["run"]["limit"] == "generations or budget" and conf["config"]["budget"] == 300
    last = records(tmp_path / "capped")[-1]
    assert last["evaluations"] >= 300 and last["generation"] < presets.GENERATIONS["smoke"]
    assert records(tmp_path / "capped")[-2]["evaluations"] < 300
    # a smoke run ends at the preset's generations; raising --generations on resume extends it,
    # to the same run as one started with the larger count
    smoke = presets.GENERATIONS["smoke"]
    _run("static", tmp_path / "short", "--preset", "smoke")
    assert records(tmp_path / "short")[-1]["generation"] == smoke
    train.main("static", ["--resume", str(tmp_path / "short"), "--generations", str(smoke + 4)])
    _run("static", tmp_path / "long", "--preset", "smoke", "--generations", str(smoke + 4))
    assert records(tmp_path / "short")[-1]["generation"] == smoke + 4
    assert_same_files(tmp_path / "short", tmp_path / "long")


def test_static_and_rri_of_one_seed_are_independent(tmp_path):
    """Static and RRI of seed 0 differ from generation 0 on (initial bodies, first-generation
    fitness), although RRI's first block trains on the same flat ground as Static. With one key for
    both (the earlier ``PRNGKey(seed)``) they would draw the same numbers and be identical."""
    for method in ("static", "rri"):
        _run(method, tmp_path / method, "--preset", "smoke", "--generations", "1")
    h = {m: history.load(tmp_path / m) for m in ("static", "rri")}
    assert [list(h[m].generation) for m in h] == [[0, 1], [0, 1]]
    assert records(tmp_path / "rri")[0]["env_name"] == "flat"
    assert not np.array_equal(h["static"].legs[0], h["rri"].legs[0])  # initial populations
    f_s, f_r = h["static"].fitness[1], h["rri"].fitness[1]
    assert np.all(np.isfinite(f_s)) and np.all(np.isfinite(f_r))
    assert not np.any(f_s == f_r)  # every first-generation fitness differs

    keys = {m: presets.method_key(m, 0) for m in METHODS}
    assert len({tuple(np.asarray(k).tolist()) for k in keys.values()}) == 3
    # the pairing the per-method keys remove: one shared key gives identical first generations
    cfg_s = presets.build_config("static", "smoke")
    cfg_r = presets.build_config("rri", "smoke")
    shared = jax.random.PRNGKey(0)
    s1, _ = curricula.Static.step(curricula.Static.init(shared, cfg_s), cfg_s, stand_in.fake_eval_fn)
    r1, _ = curricula.RRI.step(curricula.RRI.init(shared, cfg_r), cfg_r, stand_in.fake_eval_fn)
    assert jnp.array_equal(s1.pop.fitness, r1.pop.fitness)
    own_s, _ = curricula.Static.step(curricula.Static.init(keys["static"], cfg_s), cfg_s,
                                     stand_in.fake_eval_fn)
    np.testing.assert_array_equal(np.asarray(own_s.pop.fitness), f_s)  # the runner uses method_key
