"""The study (``poetjax.run.study``) and the report (``poetjax.analysis.report``) end to end on
tiny stand-in-evaluation runs."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from poetjax import durations, runfiles
from poetjax.analysis import report, rundirs, suite_scores

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_study_then_report_end_to_end(tmp_path):
    from poetjax.analysis import suites
    from poetjax.run import study

    out = tmp_path / "study"
    args = dict(out=out, seeds=[0], methods=["static", "poet"], preset="smoke", generations=3,
                evaluation="stand-in")
    dirs = study.run(**args)
    assert [d.name for d in dirs] == ["static-seed0", "poet-seed0"]
    assert all(runfiles.status(d) == "finished" for d in dirs)
    log = json.loads((out / "study.json").read_text())
    assert set(log["runs"]) == {"static-seed0", "poet-seed0"}
    assert all(r["seconds"] > 0 and r["generations"] == 3 for r in log["runs"].values())
    # a second call skips finished runs; a longer cap resumes them
    mtime = (dirs[0] / "metrics.jsonl").stat().st_mtime
    study.run(**args)
    assert (dirs[0] / "metrics.jsonl").stat().st_mtime == mtime
    assert runfiles.status(out / "rri-seed0") == "missing"

    rep = tmp_path / "report"
    cfg = report.ReportConfig(suite=suites.SuiteConfig(per_category=3), local_per_class=2,
                              grid_bins=8)
    res = report.build(rundirs.expand([out]), rep, cfg=cfg)
    for name in report.FIGURES:
        data = (rep / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 2000, name
    md = (rep / "report.md").read_text()
    names = [f["finding"] for f in res["findings"]]
    assert len(names) == 17
    for f in res["findings"]:
        assert f["finding"] in md
        assert f["verdict"] in ("holds", "reversed", "not significant", "does not hold",
                                "not measured")
    assert "FAKE evaluation" in md
    # RRI is absent: its findings are "not measured"; with one run each nothing is significant
    verdicts = {f["finding"]: f["verdict"] for f in res["findings"]}
    assert verdicts["POET final diversity > RRI"] == "not measured"
    assert verdicts["POET final diversity > Static"] == "not significant"
    results = json.loads((rep / "results.json").read_text())
    assert set(results["generalisation"]) == {"flat", "simple", "one", "two", "three"}
    assert len(results["generalisation"]["two"]["poet"]) == 3
    assert set(results["local_generalisation"]) == {"0", "1", "2", "4", "8"}
    assert len(results["local_generalisation"]["8"]["static"]) == 2
    # each run's two suites scored by this report and kept in REPORT/scores (score_store)
    assert [(r["run"], r["suite"], r["source"]) for r in results["scoring"]] == [
        (str(d), s, "scored (not stored)") for d in dirs for s in ("global", "local")]
    assert sorted(p.name for p in (rep / suite_scores.SCORES_DIR).iterdir()) == sorted(
        f"{d.name}.{s}.npz" for d in dirs for s in ("global", "local"))
    assert "Suite scores: 4 (run, suite) sets, 4 scored by this report in" in md
    # final diversity is the tracked (flat-pair) population's, as logged in metrics.jsonl
    for d in dirs:
        run = rundirs.load(d)
        m = run.metrics[-1]["diversity"]
        got = results["final_diversity"][run.method][0]
        np.testing.assert_allclose(got, m, rtol=1e-4)
    assert results["strips"]["poet"]["generations"][0] == 0
    # equal-length runs: report.md names the matched window; the figure has both axes
    assert results["window"] == {"start": 0, "end": 3, "equal_length": True,
                                 "text": "generations 0-3 (every run ran 3 generations)",
                                 "suites_missing": None}
    assert "Matched generation window: generations 0-3 (every run ran 3 generations)" in md
    assert "WARNING" not in md
    fig = res["figures"]["diversity_over_generations.png"]
    assert [ax.get_xlabel().split(" ")[0] for ax in fig.axes[:2]] == ["generation", "evaluations"]

    # per POET run its environments (created, admitted beyond the root, ANNECS); none for Static
    envs = {Path(r["path"]).name: r["environments"] for r in results["runs"]}
    assert envs["static-seed0"] is None
    poet_metrics = rundirs.load(dirs[1]).metrics
    assert envs["poet-seed0"]["creation_steps"] == sum(r["create"] for r in poet_metrics)
    assert envs["poet-seed0"]["annecs"] == poet_metrics[-1]["annecs"]
    assert envs["poet-seed0"]["admitted_beyond_root"] == len(
        json.loads((dirs[1] / "lineage.json").read_text())["environments"]) - 1
    assert "## POET's environments" in md and f"| `{dirs[1]}` | " in md

    # the environment lineage of the POET run and one walker clip per method, embedded
    from PIL import Image

    assert [p["file"] for p in results["lineage"]] == ["lineage_poet-seed0.png"]
    assert (rep / "lineage_poet-seed0.png").read_bytes().startswith(PNG)
    assert "## POET environment lineage" in md and "![lineage_poet-seed0.png]" in md
    assert [c["file"] for c in results["clips"]] == ["walker_static.gif", "walker_poet.gif"]
    for c in results["clips"]:
        assert f"![{c['file']}]({c['file']})" in md
        with Image.open(rep / c["file"]) as im:
            assert im.n_frames == c["frames"] >= 40 * len(c["segments"]) >= 40


@pytest.mark.slow
def test_report_matches_generations_refuses_unequal_runs_and_names_the_tracked_switch(tmp_path):
    """Runs of unequal length (POET 16 generations, Static 10): the report and the suites refuse
    them, naming the lengths; with ``allow_unequal`` every per-generation measure uses the common
    window 0-10 (report.md names it and flags the runs) and the suites are not measured. The smoke
    POET run evicts its root pair (4 pairs at most), and the report says from which generation the
    tracked pair is another one."""
    from poetjax.run import train
    from poetjax.analysis.suite_scores import run_eval_fn as eval_fn_for
    from poetjax.analysis import diversity, matching

    poet_dir, static_dir = tmp_path / "poet-seed0", tmp_path / "static-seed0"
    train.main("poet", ["--preset", "smoke", "--evaluation", "stand-in", "--out", str(poet_dir)])
    train.main("static", ["--preset", "smoke", "--evaluation", "stand-in", "--generations", "10", "--out",
                           str(static_dir)])
    dirs = [static_dir, poet_dir]
    with pytest.raises(ValueError, match=r"comparing methods needs runs of equal length(.|\n)*"
                                         r"10 generations: .*static-seed0(.|\n)*16 generations"):
        report.build(dirs, tmp_path / "r0", eval_fn_for, strips=False)
    with pytest.raises(ValueError, match="--allow-unequal"):
        report.build(dirs, tmp_path / "r1")
    runs = [rundirs.load(d) for d in dirs]
    with pytest.raises(ValueError, match=r"the generalisation suites \(scored on final "
                                         r"populations\) needs runs of equal length"):
        suite_scores.score_suites(rundirs.by_method(runs), eval_fn_for, report.ReportConfig())
    assert not (tmp_path / "r0" / "report.md").exists()

    cfg = report.ReportConfig(allow_unequal=True, grid_bins=8)
    res = report.build(dirs, tmp_path / "r", eval_fn_for, cfg, strips=False)
    assert res["window"]["end"] == 10 and not res["window"]["equal_length"]
    md = (tmp_path / "r" / "report.md").read_text()
    assert "Matched generation window: generations 0-10, the shortest run's" in md
    assert "late coverage covers generations 8-10" in md
    assert "diversity averaged over generations 1-10: median POET" in md
    assert "feature-map coverage of generations 8-10: median POET" in md
    assert "population diversity at generation 10: median POET" in md
    assert "WARNING: the runs are of unequal length" in md
    suite_findings = [f for f in res["findings"]
                      if "Fig. 6" in f["paper"] or "Fig. 7" in f["paper"]]
    assert len(suite_findings) == 8
    assert all(f["verdict"] == "not measured" and "unequal length" in f["measured"]
               for f in suite_findings)
    assert not (tmp_path / "r" / "generalisation.png").exists()
    # every measure at generation <= 10, POET included
    poet = rundirs.load(poet_dir)
    rec = {r["generation"]: r for r in poet.metrics}
    np.testing.assert_allclose(res["mean_diversity"]["poet"][0],
                               np.mean([rec[g]["diversity"] for g in range(1, 11)]))
    np.testing.assert_allclose(res["final_diversity"]["poet"][0], rec[10]["diversity"], rtol=1e-4)
    tracked = poet.history.tracked()
    at10 = tracked.legs[np.flatnonzero(tracked.generation == 10)[0]]
    assert res["final_diversity"]["poet"][0] == pytest.approx(diversity.population(at10))
    run_rows = {r["method"]: r for r in res["runs"]}
    assert run_rows["poet"]["generations"] == 16
    assert run_rows["poet"]["evaluations_at_window_end"] == rec[10]["evaluations"]
    # the diversity figure: generation axis cut at 10, and an evaluations-axis panel
    fig = res["figures"]["diversity_over_generations.png"]
    ax_g, ax_e = fig.axes[:2]
    assert max(max(line.get_xdata()) for line in ax_g.lines) == 10
    assert "evaluations" in ax_e.get_xlabel()
    assert max(max(line.get_xdata()) for line in ax_e.lines) == rec[10]["evaluations"]
    # the root pair was evicted: the tracked pair's switch is reported
    sw = matching.tracked_switch(poet.history)
    assert sw is not None and sw["env_id"] != 0
    assert tracked.env_id[tracked.generation == sw["generation"] - 1][0] == 0
    assert run_rows["poet"]["tracked_switch"] == sw
    assert (f"from generation {sw['generation']} on it is environment {sw['env_id']}, not the "
            f"root (flat) pair") in md
    assert run_rows["static"]["tracked_switch"] is None


def test_a_study_run_stopped_by_a_signal_keeps_its_time(tmp_path, monkeypatch, capsys):
    """SIGTERM ends ``train`` with SystemExit(143) after saving a checkpoint; the study still adds
    the run's time, generations and evaluations to study.json before the exit goes on."""
    import signal

    from poetjax.run import loop, study

    real = study.train

    def at_generation_3(generation, record):  # SIGTERM's own path: save, then SystemExit(143)
        if generation == 3:
            raise loop.Interrupted(signal.SIGTERM)

    def stopped(method, **kw):
        return real(method, **dict(kw, progress_fn=at_generation_3))

    monkeypatch.setattr(study, "train", stopped)
    out = tmp_path / "study"
    with pytest.raises(SystemExit) as e:
        study.run(out=out, seeds=[0], methods=["static"], preset="smoke", generations=4,
                  evaluation="stand-in")
    assert e.value.code == 143
    entry = json.loads((out / "study.json").read_text())["runs"]["static-seed0"]
    assert entry["generations"] == 3 and entry["evaluations"] == 3 * 16 and entry["seconds"] > 0
    assert runfiles.status(out / "static-seed0") == "unfinished"
    first = entry["seconds"]
    monkeypatch.setattr(study, "train", real)  # rerun: resumed to the 4 generations, time added
    capsys.readouterr()
    study.run(out=out, seeds=[0], methods=["static", "rri"], preset="smoke", generations=4,
              evaluation="stand-in")
    said = capsys.readouterr().out
    # before each run: where it stands and the time left at study.json's seconds per generation
    # (RRI has none yet: it takes the other runs' rate)
    per_gen = first / 3
    assert (f"[study] run 1 of 2: {out / 'static-seed0'}: generation 3 of 4, resuming; about "
            f"{durations.fmt_duration(per_gen * (1 + 4))} left for this call's 2 run(s) to go") in said
    assert f"[study] run 2 of 2: {out / 'rri-seed0'}: starting; about " in said
    assert study.left_seconds({"runs": {}}, [("static", 0, 4)]) is None
    log = {"runs": {"a": {"method": "static", "seconds": 30.0, "generations": 3},
                    "b": {"method": "poet", "seconds": 20.0, "generations": 1},
                    "c": {"method": "rri", "seconds": 5.0, "generations": 0}}}
    assert study.seconds_per_generation(log) == {"static": 10.0, "poet": 20.0, "*": 12.5}
    # each method at its own rate, RRI (no generation yet) at all runs' rate, a run past its
    # length costs nothing
    assert study.left_seconds(log, [("static", 1, 4), ("rri", 0, 2), ("poet", 5, 4)]) == 55.0
    entry = json.loads((out / "study.json").read_text())["runs"]["static-seed0"]
    assert entry["generations"] == 4 and entry["seconds"] > first
    assert runfiles.status(out / "static-seed0") == "finished"


def test_studies_running_into_one_folder_keep_each_others_entries(tmp_path, monkeypatch):
    """Two study processes of other seeds in one OUT: an entry another process writes to
    study.json while this one runs is still there when this run adds its own."""
    from poetjax.run import study

    real = study.train
    out = tmp_path / "study"
    other = {"method": "rri", "seed": 1, "seconds": 12.5, "generations": 7, "evaluations": 112}

    def beside_another(method, **kw):  # the other process finishes a run meanwhile
        (out / "study.json").write_text(json.dumps({"runs": {"rri-seed1": other}}))
        return real(method, **kw)

    monkeypatch.setattr(study, "train", beside_another)
    study.run(out=out, seeds=[0], methods=["static"], preset="smoke", generations=2,
              evaluation="stand-in")
    runs = json.loads((out / "study.json").read_text())["runs"]
    assert runs["rri-seed1"] == other
    assert runs["static-seed0"]["generations"] == 2 and runs["static-seed0"]["seconds"] > 0


def test_a_killed_report_scores_only_what_it_does_not_hold(tmp_path):
    """The suites' scores are kept per run (REPORT/scores, ``score_store``): a report killed
    after its first run's scoring keeps that run's two files; the next report loads them and
    scores only the second run, and its scores equal an unstored report's bit for bit. A damaged
    file, or another suite key, is scored again, never trusted."""
    from poetjax.analysis import score_store, suites
    from poetjax.analysis.suite_scores import run_eval_fn
    from poetjax.run import train

    dirs = [tmp_path / f"static-seed{s}" for s in (0, 1)]
    for s, d in enumerate(dirs):
        train.main("static", ["--preset", "smoke", "--evaluation", "stand-in", "--generations", "2",
                              "--seed", str(s), "--out", str(d)])
    groups = rundirs.by_method([rundirs.load(d) for d in dirs])
    cfg = report.ReportConfig(suite=suites.SuiteConfig(per_category=2), local_per_class=2)
    store = tmp_path / "rep" / suite_scores.SCORES_DIR

    class Killed(Exception):
        pass

    calls = []

    def dies_at_the_second_run(run):
        calls.append(run.path.name)
        if len(calls) == 2:
            raise Killed
        return run_eval_fn(run)

    with pytest.raises(Killed):
        suite_scores.score_suites(groups, dies_at_the_second_run, cfg, lambda *_: None, store)
    assert sorted(p.name for p in store.iterdir()) == ["static-seed0.global.npz",
                                                       "static-seed0.local.npz"]
    gen, loc, recs = suite_scores.score_suites(groups, run_eval_fn, cfg, lambda *_: None, store)
    assert [(r["suite"], r["source"]) for r in recs] == [
        ("global", "stored"), ("local", "stored"),
        ("global", "scored (not stored)"), ("local", "scored (not stored)")]
    plain, plain_loc, plain_recs = suite_scores.score_suites(groups, run_eval_fn, cfg,
                                                             lambda *_: None)
    assert {r["source"] for r in plain_recs} == {"scored"}
    for c in suites.CATEGORIES:
        assert len(gen[c]["static"]) == 2 * 2
        np.testing.assert_array_equal(gen[c]["static"], plain[c]["static"])
    for k in cfg.local_counts:
        np.testing.assert_array_equal(loc[k]["static"], plain_loc[k]["static"])
    # a third report loads all four; a truncated file and another eval seed score again
    _, _, again = suite_scores.score_suites(groups, run_eval_fn, cfg, lambda *_: None, store)
    assert {r["source"] for r in again} == {"stored"}
    damaged = store / "static-seed1.local.npz"
    damaged.write_bytes(damaged.read_bytes()[:40])
    _, loc2, recs2 = suite_scores.score_suites(groups, run_eval_fn, cfg, lambda *_: None, store)
    assert [r["source"].split(" (")[0] for r in recs2] == ["stored", "stored", "stored", "scored"]
    assert "unreadable" in recs2[3]["source"]
    np.testing.assert_array_equal(loc2[8]["static"], plain_loc[8]["static"])
    other = dataclasses.replace(cfg, eval_seed=1)
    _, _, recs3 = suite_scores.score_suites(groups, run_eval_fn, other, lambda *_: None, store)
    assert all("stored for another program, input or machine" in r["source"] for r in recs3)
    # scored ahead (``--scores-only``): the suites into REPORT/scores and nothing else; a full
    # report of the same runs and suites then loads every one
    from experiments import report as report_cli

    ahead = tmp_path / "ahead"
    got = report_cli.main([str(d) for d in dirs] + ["--out", str(ahead), "--scores-only",
                                                    "--per-category", "2", "--local-per-class", "2"])
    assert [p.name for p in ahead.iterdir()] == [suite_scores.SCORES_DIR]
    assert [(Path(r["run"]).name, r["suite"], r["source"]) for r in got["scoring"]] == [
        (d.name, suite, "scored (not stored)") for d in dirs for suite in ("global", "local")]
    res = report.build(dirs, ahead, run_eval_fn, dataclasses.replace(cfg, clip_steps=0),
                       log=lambda *_: None)
    assert [r["source"] for r in res["scoring"]] == ["stored"] * 4
    np.testing.assert_array_equal(res["generalisation"]["flat"]["static"], plain["flat"]["static"])
    # the digest covers the machine: another CPU's stored scores are not used
    h = score_store.machine()
    assert score_store.digest("p", [np.zeros(2)], h) != score_store.digest(
        "p", [np.zeros(2)], {**h, "vector_isa": "avx2" if h["vector_isa"] != "avx2" else "avx"})
