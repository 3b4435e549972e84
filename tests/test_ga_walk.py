"""experiments.ga_walk on a real run directory (Static, smoke preset, the stand-in evaluation):
the summary's counts and first-200 generation come from metrics.jsonl, and the curves are drawn."""

import json

import pytest

import poetjax
from experiments import ga_walk
from poetjax import runfiles


def test_summary_and_curves_of_a_static_run(tmp_path):
    run = tmp_path / "static-seed3"
    poetjax.train("static", preset="smoke", seed=3, out=run, evaluation="stand-in",
                  overrides={"generations": 3})
    recs = ga_walk.records(run)
    assert [r["generation"] for r in recs] == [1, 2, 3]  # generation 0 left out
    s = ga_walk.summarise(run)
    assert (s["seed"], s["pop_size"], s["horizon"], s["generations"]) == (3, 8, 100, 3)
    assert (s["rollouts"], s["init_bound"], s["crowding"]) == (4, 1.0, "deterministic")
    assert s["final_fresh_best"] == recs[-1]["fresh_best"] and s["legs"] == recs[-1]["best_legs"]
    assert s["env_steps"] == sum(r["env_steps"] for r in recs)
    assert s["wall_seconds"] > 0.0
    (machine,) = s["machines"]  # one start, on this machine
    assert machine["generation"] == 0 and machine["cpu"] == runfiles.cpu_model()
    fresh = [r["fresh_best"] for r in recs]
    want = next((r["generation"] for r, f in zip(recs, fresh) if f >= ga_walk.CRITERION), None)
    assert s["first_generation_200"] == want and s["best_fresh_best"] == max(fresh)
    assert s["trend"] is None  # 3 records: too few to fit
    (span,) = s["spans"]  # 3 generations: one span, shorter than SPAN
    assert span["generations"] == [1, 3] and span["fresh_best_max"] == round(max(fresh), 1)
    assert span["mean_median"] == round(sorted(r["mean_fitness"] for r in recs)[1], 1)
    out = ga_walk.main([str(run), "--out", str(tmp_path / "docs")])
    assert (tmp_path / "docs" / "curves.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "docs" / "summary.json").read_text())
    assert saved["runs"] == [s] == out["runs"] and saved["criterion"] == 200.0
    walker = {"mean_return": 1.5}
    (tmp_path / "docs" / "summary.json").write_text(json.dumps(dict(saved, walker=walker)))
    again = ga_walk.main([str(run), "--out", str(tmp_path / "docs")])  # no --export: kept
    assert again["walker"] == {"mean_return": 1.5} and again["runs"] == [s]
    with pytest.raises(SystemExit) as refused:  # the walker's run must be one of those summarised
        ga_walk.main([str(run), "--out", str(tmp_path / "docs"), "--export",
                      "--walker-from", str(tmp_path / "other")])
    assert refused.value.code == 2


def test_trend_fits_the_latest_window_robustly_and_extrapolates_to_the_criterion():
    import numpy as np

    rng = np.random.default_rng(0)
    g = np.arange(1, 301)
    # flat at 40 for 150 generations, then +0.5 per generation, noisy, with lucky outliers
    f = np.where(g <= 150, 40.0, 40.0 + 0.5 * (g - 150)) + rng.normal(0, 3, g.size)
    f[[210, 250, 280]] = 190.0
    fresh = [float(v) for v in f]
    fresh[200] = None  # a record without a fresh best
    sec = np.full(g.size, 60.0)
    sec[260] = 2000.0  # a paused generation
    t = ga_walk.trend(g, fresh, sec)
    assert t["window"] == [201, 300] and t["records"] == 99 and t["level_shift"] is None
    assert json.loads(json.dumps(t)) == t and type(t["slope_per_100"]) is float
    assert abs(t["slope_per_100"] - 50.0) < 3.0
    assert t["slope_per_100_95ci"][0] < t["slope_per_100"] < t["slope_per_100_95ci"][1]
    assert abs(t["fresh_best_at_end"] - 115.0) < 2.0
    want = (200.0 - t["intercept"]) / (t["slope_per_100"] / 100)
    assert abs(t["reaches_200_at"] - want) <= 1.5 and 460 <= t["reaches_200_at"] <= 480
    assert t["median_step_seconds"] == 60.0
    assert t["hours_to_200"] == round((t["reaches_200_at"] - 300) * 60.0 / 3600, 1)
    flat = ga_walk.trend(g, [40.0 - 0.01 * x for x in g], sec)  # falling: never reaches 200
    assert flat["slope_per_100"] < 0 and flat["reaches_200_at"] is None
    assert flat["hours_to_200"] is None
    assert ga_walk.trend(g[:19], fresh[:19], sec[:19]) is None
    assert ga_walk.trend([], [], []) is None  # a run without records yet
    whole = ga_walk.trend(g, fresh, sec, window=1000)  # the whole run: the flat start is split off
    assert 140 <= whole["level_shift"] <= 165 and whole["window"] == [whole["level_shift"], 300]
    assert abs(whole["slope_per_100"] - 50.0) < 5.0


def test_trend_after_a_climb_fits_the_level_and_a_fall_is_not_a_shift():
    import numpy as np

    rng = np.random.default_rng(1)
    g = np.arange(1, 101)
    # level at 0 for 40 generations, a climb of 50 over 20, level at 50 since: no slope to 200
    f = np.clip((g - 40) * 2.5, 0.0, 50.0) + rng.normal(0, 2, g.size)
    f[[75, 90]] = -100.0  # two generations whose best fell in its fresh rollouts
    t = ga_walk.trend(g, [float(v) for v in f], np.full(g.size, 60.0))
    assert 55 <= t["level_shift"] <= 66 and t["window"] == [t["level_shift"], 100]
    lo, hi = t["slope_per_100_95ci"]
    assert lo < 0 < hi and abs(t["slope_per_100"]) < 4 and abs(t["fresh_best_at_end"] - 50) < 2
    assert t["reaches_200_at"] is None and t["hours_to_200"] is None  # level: no extrapolation
    assert ga_walk.level_shift(g[60:].astype(float), f[60:]) is None  # the level alone: one line
    line = np.arange(100, dtype=float)
    assert ga_walk.level_shift(line, 3.0 * line) is None  # an exact line: round-off splits nothing
    # a fall in the first or last generation is cleaned as one inside: its end's level is the
    # Theil-Sen line of the 9 records there (an exact line's ends are left where they are)
    climb = 40.0 + 0.5 * line + rng.normal(0, 2, line.size)
    fell = climb.copy()
    fell[[0, -1]] = -100.0
    got = ga_walk._cleaned(fell)
    assert abs(got[0] - 40.0) < 6 and abs(got[-1] - 89.5) < 6, (got[0], got[-1])
    np.testing.assert_array_equal(got[1:-1], ga_walk._cleaned(climb)[1:-1])
    np.testing.assert_allclose(ga_walk._cleaned(3.0 * line), 3.0 * line, atol=1e-9)


def test_labels_tell_apart_runs_of_the_same_name(tmp_path):
    a, b, c = (tmp_path / "ga_walk/runs/static-seed0", tmp_path / "study_cpu/runs/static-seed0",
               tmp_path / "ga_walk/runs/static-seed1")
    assert ga_walk.labels([a, b, c]) == ["ga_walk/static-seed0", "study_cpu/static-seed0",
                                         "static-seed1"]
    assert ga_walk.labels([a, c]) == ["static-seed0", "static-seed1"]


def test_box2d_compare_scores_the_fittest_with_their_legs_in_both(tmp_path, monkeypatch):
    """box2d.json: the TOP fittest of the latest checkpoint, fittest first, each with its own legs
    in gymnasium's walker (poetjax's side faked here: its evaluation is tested elsewhere)."""
    import dataclasses

    import numpy as np

    from experiments import box2d_walker as b2
    from poetjax import evaluate

    run = tmp_path / "static-seed3"
    poetjax.train("static", preset="smoke", seed=3, out=run, evaluation="stand-in",
                  overrides={"generations": 2})
    weights, legs, fitness, generation = ga_walk._latest_population(run)
    assert generation == 2
    seen = {}

    def fake_episodes(key, w, lg, params, rollouts, max_steps):
        seen.update(legs=np.asarray(lg), steps=max_steps)
        n = w.shape[0]
        zeros = {f.name: np.zeros((n, rollouts)) for f in dataclasses.fields(evaluate.EpisodeStats)}
        return evaluate.EpisodeStats(**dict(zeros, ret=np.arange(n * rollouts, dtype=np.float32)
                                            .reshape(n, rollouts)))

    from experiments import parity

    limp_legs = []
    monkeypatch.setattr(ga_walk, "TOP", 2)
    monkeypatch.setattr(evaluate, "episodes", fake_episodes)
    monkeypatch.setattr(parity, "limp_walker", lambda legs: limp_legs.append(legs) or {"x": 1})
    res = ga_walk.box2d_compare(run, tmp_path, rollouts=1)
    order = np.argsort(-fitness)[:2]
    assert [r["individual"] for r in res["individuals"]] == order.tolist()
    np.testing.assert_array_equal(seen["legs"], legs[order])
    assert seen["steps"] == 1000
    for r in res["individuals"]:
        i = r["individual"]
        direct = b2.episode(ga_walk.CHECK_SEED, "flat", weights=weights[i], legs=legs[i])
        assert r["box2d"]["returns"] == [direct["ret"]] and r["legs"] == legs[i].tolist()
        posed = b2.episode(ga_walk.CHECK_SEED, "flat", weights=weights[i], legs=legs[i],
                           assembled=0.03)
        assert r["box2d_assembled"]["returns"] == [posed["ret"]] != [direct["ret"]]
    assert [r["poetjax"]["returns"] for r in res["individuals"]] == [[0.0], [1.0]]
    # the fittest bodies' limp collapse (parity's, faked here: it is tested in test_parity)
    assert [r["individual"] for r in res["limp"]] == order.tolist()
    np.testing.assert_array_equal(np.stack(limp_legs), legs[order])
    assert res["limp"][0]["x"] == 1
    saved = json.loads((tmp_path / "box2d.json").read_text())
    assert saved["generation"] == 2
    assert saved["median_mean_return"]["poetjax"] == 0.5 == res["median_mean_return"]["poetjax"]
