"""poetjax.analysis: diversity, morphology history (+ the runner's hook), feature maps, scoring."""

import shutil

import numpy as np

from poetjax import ga, morphology, runfiles
from poetjax.analysis import diversity, feature_maps, history


def _legs(rng, *shape):
    return rng.uniform(morphology.LOW, morphology.HIGH, shape + (8,)).astype(np.float32)


def test_diversity_equals_brute_force():
    rng = np.random.default_rng(0)
    legs = _legs(rng, 7)
    brute_ind = np.array([np.mean([np.abs(legs[i].astype(float) - legs[j]).sum()
                                   for j in range(7) if j != i]) for i in range(7)])
    np.testing.assert_allclose(diversity.individual(legs), brute_ind, rtol=1e-12)
    np.testing.assert_allclose(diversity.population(legs), brute_ind.mean(), rtol=1e-12)
    # the GA's logged diversity is the same quantity
    np.testing.assert_allclose(float(ga.diversity(legs)), brute_ind.mean(), rtol=1e-5)
    # batched and degenerate cases
    batch = _legs(rng, 3, 5)
    np.testing.assert_allclose(diversity.population(batch),
                               [diversity.population(b) for b in batch])
    assert diversity.population(legs[:1]) == 0.0
    assert diversity.population(np.repeat(legs[:1], 4, 0)) == 0.0


def test_features_and_qd_grid_brute_force():
    rng = np.random.default_rng(1)
    legs = _legs(rng, 200)
    fit = rng.normal(size=200)
    fit[:5] = -np.inf  # unevaluated bodies count but never are "best"
    length, width = feature_maps.features(legs)
    np.testing.assert_allclose(length, np.asarray(morphology.total_length(legs)), rtol=1e-6)
    np.testing.assert_allclose(width, np.asarray(morphology.total_width(legs)), rtol=1e-6)
    grid = feature_maps.qd_grid(legs, fit, bins=(6, 4))
    assert grid.best.shape == grid.count.shape == (6, 4)
    le, we = grid.length_edges, grid.width_edges
    for i in range(6):
        for j in range(4):
            inside = ((length >= le[i]) & ((length < le[i + 1]) | (i == 5))
                      & (width >= we[j]) & ((width < we[j + 1]) | (j == 3)))
            assert grid.count[i, j] == inside.sum()
            ok = inside & np.isfinite(fit)
            if ok.any():
                assert grid.best[i, j] == fit[ok].max()
            else:
                assert np.isnan(grid.best[i, j])
    assert grid.count.sum() == 200
    assert 0 < grid.coverage <= 1
    # bodies at the extremes of the morphology space fall in the corner cells
    g2 = feature_maps.qd_grid(np.stack([morphology.LOW, morphology.HIGH]), [1.0, 2.0], bins=5)
    assert g2.best[0, 0] == 1.0 and g2.best[-1, -1] == 2.0


def test_qd_good_cell_threshold_lies_inside_the_range_for_negative_fitness():
    from poetjax.analysis.report import quality_threshold

    corners = np.stack([morphology.LOW, morphology.HIGH])
    grids = [feature_maps.qd_grid(corners, [-110.0, -90.0], bins=5),
             feature_maps.qd_grid(corners, [-100.0, -105.0], bins=5)]
    t = quality_threshold(grids, 0.5)
    assert t == -100.0  # half-way from the worst filled cell (-110) to the best (-90)
    assert [g.filled(t) for g in grids] == [1 / 25, 1 / 25]  # 0.5 x best (-45) would fill none
    assert np.isnan(quality_threshold([feature_maps.qd_grid(corners, [-np.inf] * 2, bins=5)], 0.5))


class _State:
    def __init__(self, gen, legs, fitness, active=None, env_id=None):
        self.generation = gen
        self.pop = ga.Population(weights=None, legs=legs, fitness=fitness)
        if active is not None:
            self.active, self.env_id = active, env_id


def test_history_roundtrip_truncate_and_tracked(tmp_path):
    rng = np.random.default_rng(2)
    w = history.HistoryWriter(tmp_path, fresh=True)
    pops = {}
    for g in range(4):
        legs = _legs(rng, 3, 5)
        fit = rng.normal(size=(3, 5)).astype(np.float32)
        # POET-like: slot 1 is the root (env 0) from g = 0; slot 0 (env 2) joins at g = 2
        active = np.array([g >= 2, True, g >= 1])
        env_id = np.array([2, 0, 1])
        w.append(_State(g, legs, fit, active, env_id))
        pops[g] = (legs, fit, active)
    h = history.load(tmp_path)
    assert h.pop_size == 5
    assert list(h.generation) == [0, 1, 1, 2, 2, 2, 3, 3, 3]
    t = h.tracked()
    assert list(t.generation) == [0, 1, 2, 3] and set(t.env_id) == {0}
    for k, g in enumerate(t.generation):
        np.testing.assert_array_equal(t.legs[k], pops[g][0][1])
        np.testing.assert_array_equal(t.fitness[k], pops[g][1][1])
    legs, fit, gen = h.bodies()
    assert legs.shape == (9 * 5, 8) and fit.shape == gen.shape == (45,)
    # a record cut short by a kill is ignored, then removed by truncate
    with open(tmp_path / runfiles.MORPHOLOGIES_FILE, "ab") as f:
        f.write(b"\x00" * 20)
    assert len(history.load(tmp_path).generation) == 9
    assert history.truncate(tmp_path, 1) == 3
    assert list(history.load(tmp_path).generation) == [0, 1, 1]
    # single-population states (Static / RRI)
    (tmp_path / "s").mkdir()
    w2 = history.HistoryWriter(tmp_path / "s", fresh=True)
    w2.append(_State(0, _legs(rng, 4), np.full(4, -np.inf, np.float32)))
    h2 = history.load(tmp_path / "s")
    assert h2.legs.shape == (1, 4, 8) and np.all(np.isneginf(h2.fitness))
    assert len(history.load(tmp_path / "nothing").generation) == 0


def test_runner_writes_history_and_resume_truncates(tmp_path):
    import jax

    from poetjax import programs
    from poetjax.run import rundir, train
    from poetjax.analysis import rundirs

    d = tmp_path / "st"
    train.main("static", ["--preset", "smoke", "--evaluation", "stand-in", "--generations", "5",
                           "--checkpoint-every", "2", "--out", str(d)])
    h = history.load(d)
    assert list(h.generation) == list(range(6))
    run = rundirs.load(d)
    # the logged diversity is the recorded population's
    g, _, div = run.diversity_curve()
    np.testing.assert_allclose(div, diversity.population(h.legs[1:]), rtol=1e-4)
    np.testing.assert_array_equal(h.legs[-1], run.final["legs"])
    # as if killed after writing generation 5 (and part of 6) but before checkpointing it:
    # resume truncates the history back to the checkpoint (4) and rewrites 5, 6, 7 once each
    with open(d / runfiles.MORPHOLOGIES_FILE, "ab") as f:
        f.write(np.full(10, 6, np.float32).tobytes())
    shutil.rmtree(d / "checkpoints" / "5")
    with open(d / runfiles.STARTS_FILE, "a") as f:
        f.write('{"generation": 4, "cut by a ki')  # a line cut by a kill
    train.main("static", ["--resume", str(d), "--generations", "7"])
    h = history.load(d)
    assert list(h.generation) == list(range(8))
    # every start and resume recorded where it ran: the cut line skipped, the resume's own kept
    starts = runfiles.read_starts(d)
    assert [(s["generation"], s["resumed"]) for s in starts] == [(0, False), (4, True)]
    src = rundir.source()
    assert src["commit"] is None or (len(src["commit"]) == 40 and isinstance(src["dirty"], bool))
    for s in starts:
        assert s["cpu"] == runfiles.cpu_model() and s["vector_isa"] == runfiles.vector_isa()
        assert s["backend"] == "cpu" and s["devices"] >= 1 and s["processes"] == 1
        assert s["jax"] == jax.__version__ and s["utc"].endswith("+00:00")
        # the code they ran at: poetjax's source digest, and its commit in a git checkout
        assert s["code"] == programs.code_digest()[:16]
        assert (s["commit"], s["dirty"]) == (src["commit"], src["dirty"])


def test_score_in_envs_matches_loop():
    import jax

    from poetjax.stand_in import fake_eval_fn
    from poetjax import terrain
    from poetjax.analysis import scoring

    rng = np.random.default_rng(3)
    e, p = 5, 6
    w = rng.normal(size=(e, p, 2720)).astype(np.float32) * 0.1
    legs = _legs(rng, e, p)
    envs = terrain.stack([terrain.make(roughness=float(r)) for r in np.linspace(0, 4, e)])
    key = jax.random.PRNGKey(4)
    got = scoring.score_in_envs(key, w, legs, envs, fake_eval_fn)
    want = [float(np.max(fake_eval_fn(jax.random.fold_in(key, i), w[i], legs[i],
                                      jax.tree.map(lambda x: x[i], envs)))) for i in range(e)]
    np.testing.assert_allclose(got, want, rtol=1e-5)
    chunked = scoring.score_in_envs(key, w, legs, envs, fake_eval_fn, env_batch=2)
    np.testing.assert_allclose(chunked, got, rtol=1e-5)


def test_poet_environment_counts_sum_the_creation_records():
    from poetjax.analysis import rundirs

    def rec(g, creation=None, annecs=0, archive=1):
        r = {"generation": g, "create": creation is not None, "annecs": annecs,
             "archive_size": archive}
        if creation is not None:
            r["creation"] = dict(zip(("eligible", "children_valid", "children_passed", "admitted",
                                      "removed"), creation))
        return r

    metrics = [rec(1), rec(4, (0, 0, 0, 0, 0)), rec(8, (1, 4, 2, 1, 0), 1, 2), rec(9, None, 1, 2),
               rec(12, (2, 8, 3, 2, 1), 3, 4)]
    run = rundirs.Run(*[None] * len(rundirs.Run._fields))._replace(method="poet", metrics=metrics)
    assert run.environments() == {"creation_steps": 3, "created": 12, "passed_mc": 5,
                                  "admitted_beyond_root": 3, "removed": 1, "annecs": 3,
                                  "archive_size": 4}
    assert run._replace(method="poet-es").environments()["admitted_beyond_root"] == 3
    assert run._replace(method="static").environments() is None
    assert run._replace(metrics=metrics[:1]).environments()["creation_steps"] == 0
