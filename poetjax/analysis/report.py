"""The study report: the paper's figures and a report.md of its findings, from run directories.

Every across-method measure is taken at matched generations (``poetjax.analysis.matching``):
over the window ``0..G``, ``G`` the shortest run's last generation, which report.md names. Runs of
unequal length are refused unless ``ReportConfig.allow_unequal`` (then they are flagged, every
per-generation measure uses the window, "final" diversity is taken at generation ``G`` from
morphologies.bin, and the suites, which score final populations, are not measured).

``build(run_dirs, out_dir, eval_fn_for)`` reads every run (``rundirs.load``), measures

* diversity: the per-generation curve of metrics.jsonl (POET: the oldest, flat pair) up to ``G``,
  also against the evaluations spent; its mean over generations ``1..G``; the diversity at
  generation ``G`` (``diversity.population`` of the tracked population);
* feature maps: every body of ``morphologies.bin`` (all populations) up to generation ``G``, the
  QD grid per run, the fraction of cells holding a "good" body (best fitness >= lo +
  ``quality_fraction`` x (hi - lo), lo and hi the worst and best filled cell of any run, so the
  threshold lies inside the range whatever the sign of the fitness) and the late coverage (fraction of cells visited by the tracked
  population in the last ``late_fraction`` of the window: a low value = converged morphologies);
* generalisation: the tracked final population scored in the 50 environments of the global suite
  (one batched call per run); local generalisation: each final population scored in mutations of
  its own environment(s) (one batched call per run); each run's scores are kept in
  ``REPORT/scores`` (``suite_scores``), so a report killed midway, or run again, scores only the
  runs it does not hold (hours of CPU for a study at the cpu preset);
* statistics: pairwise Mann-Whitney U with Bonferroni correction per panel. Samples are runs for
  diversity and feature-map measures, and (run, environment) scores pooled over a method's runs
  for the suites (each point of the paper's box plots is one population in one environment);

and writes ``FIGURES`` (PNGs), ``report.md`` (one line per paper finding: what was measured and
whether it holds) and ``results.json`` (every number). ``eval_fn_for(run)`` gives the EvalFn a
run's populations are scored with: by default the run's own evaluation (``poetjax.stand_in``:
the physics at the run's horizon and rollouts, or the stand-in for a stand-in run). The verdicts
and report.md's text are ``poetjax.analysis.findings``.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
from pathlib import Path

import numpy as np

from poetjax import runfiles
from poetjax.analysis import (diversity, feature_maps, figures, findings, matching, rundirs, stats,
                              suites)
from poetjax.analysis.suite_scores import SCORES_DIR, run_eval_fn, score_suites
from poetjax.jsonable import jsonable

FIGURES = ("diversity_over_generations.png", "final_diversity.png", "feature_maps.png",
           "generalisation.png", "local_generalisation.png", "morphology_strip.png")


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """suite: the global suite; local_counts / local_per_class: the local suites; grid_bins: QD
    grid cells per axis; strip_every: the morphology strip's interval (the paper's 40; shorter runs
    get ~8 frames); eval_seed: rollout keys of the suites (the same for every run); env_batch:
    environments per vmapped chunk (None: all); quality_fraction, late_fraction: see the module;
    allow_unequal: report runs of unequal length (flagged, suites not measured) instead of
    refusing them."""

    suite: suites.SuiteConfig = suites.SuiteConfig()
    local_counts: tuple = suites.LOCAL_COUNTS
    local_per_class: int = 10
    grid_bins: int = feature_maps.DEFAULT_BINS
    strip_every: int = 40
    eval_seed: int = 0
    env_batch: int | None = None
    quality_fraction: float = 0.5
    late_fraction: float = 0.25
    allow_unequal: bool = False
    # walker clips (``poetjax.clips``, real physics): the best walker of the first run of each
    # method, of at most ``clip_populations`` of its populations, ``clip_steps`` env steps each
    # (None: the run's horizon; 0: no clips); ``lineage``: POET's environment tree per POET run
    clip_steps: int | None = None
    clip_populations: int = 3
    lineage: bool = True
    # keep each run's suite scores in REPORT/scores (``score_store``): a killed or repeated report
    # scores only what is not there for the same program, input and machine
    store_scores: bool = True


# --------------------------------------------------------------------------------------------------
# Measurements
# --------------------------------------------------------------------------------------------------


def _late_coverage(run, cfg, end: int) -> float:
    """Feature-map coverage of the tracked population over the late part of the window 0..end."""
    h = run.history.tracked()
    h = h.select(h.generation <= end)
    if len(h.generation) == 0:
        return float("nan")
    late = h.select(h.generation >= matching.late_start(end, cfg.late_fraction))
    if len(late.generation) == 0:
        late = h.select(h.generation == int(h.generation.max()))
    legs, fit, _ = late.bodies()
    return feature_maps.qd_grid(legs, fit, cfg.grid_bins).coverage


def _diversity_at(run, generation: int) -> float:
    """The tracked population's diversity at ``generation``: the final population's when the run
    ends there, else the one recorded in morphologies.bin (ValueError if it is not there)."""
    if run.generations == generation:
        return float(diversity.population(run.tracked_population()[1]))
    h = run.history.tracked()
    idx = np.flatnonzero(h.generation == generation)
    if idx.size == 0:
        raise ValueError(f"report: {run.path} has no morphologies.bin record of generation "
                         f"{generation}, the matched window's end")
    return float(diversity.population(h.legs[idx[0]]))


def _evaluations_at(run, generation: int) -> int:
    """The evaluations a run had spent after ``generation`` (0 before the first)."""
    e = [r["evaluations"] for r in run.metrics if r["generation"] <= generation]
    return int(e[-1]) if e else 0


def _best_per_generation(run, every: int, end: int | None = None):
    h = run.history.tracked()
    last = int(h.generation.max()) if len(h.generation) else -1
    out = []
    for g in range(0, (last if end is None else min(last, end)) + 1, every):
        idx = np.flatnonzero(h.generation == g)
        if idx.size == 0:
            continue
        f = h.fitness[idx[0]]
        i = int(np.argmax(np.where(np.isfinite(f), f, -np.inf)))
        out.append((g, h.legs[idx[0], i], float(f[i])))
    return out


# --------------------------------------------------------------------------------------------------
# Build
# --------------------------------------------------------------------------------------------------


def _compare_groups(data: dict) -> dict:
    return {g: stats.compare(v) for g, v in data.items()}


def _comparison_json(c: stats.Comparison) -> dict:
    return jsonable(c._asdict())


def _load_runs(run_dirs) -> list:
    """The runs of ``run_dirs`` (``rundirs.load``); ValueError when there are none."""
    runs = [rundirs.load(d) for d in run_dirs]
    if not runs:
        raise ValueError("report: no run directories given")
    return runs


def score_ahead(run_dirs, out_dir, eval_fn_for=run_eval_fn, cfg: ReportConfig = ReportConfig(),
                log=print) -> list[dict]:
    """Only the suites: score ``run_dirs``' final populations into ``out_dir / SCORES_DIR`` (what
    ``build`` keeps there, for the same ``cfg``), writing nothing else, so a study's finished runs
    are scored while others still run and the full report loads their scores. Returns
    ``score_suites``' records (run, suite, source, seconds)."""
    groups = rundirs.by_method(_load_runs(run_dirs))
    return score_suites(groups, eval_fn_for, cfg, log, Path(out_dir) / SCORES_DIR)[2]


def build(run_dirs, out_dir, eval_fn_for=run_eval_fn, cfg: ReportConfig = ReportConfig(),
          log=print, strips: bool = True) -> dict:
    """Write FIGURES, report.md and results.json for ``run_dirs`` to ``out_dir``; returns the
    results dict (also with the matplotlib figures under ``"figures"``, for notebooks).
    ``eval_fn_for(run) -> EvalFn`` (default ``run_eval_fn``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = _load_runs(run_dirs)
    fakes = {r.fake_eval for r in runs}
    if len(fakes) > 1:
        raise ValueError("report: mixing stand-in (--evaluation stand-in) runs with physics ones: "
                         + ", ".join(f"{r.path} (fake={r.fake_eval})" for r in runs))
    groups = rundirs.by_method(runs)
    log(f"[report] {len(runs)} runs: " + ", ".join(f"{figures.LABELS.get(m, m)} x {len(rs)}"
                                                   for m, rs in groups.items()))
    window = matching.common_window(runs)
    if not window.equal and not cfg.allow_unequal:
        raise ValueError("report: " + matching.unequal_message(window, "comparing methods")
                         + ", or report them anyway, flagged, over the common window with "
                           "--allow-unequal (the suites are then not measured)")
    end = window.end
    suites_missing = None
    if not window.equal:
        suites_missing = "runs of unequal length; the suites score final populations"
        log(f"[report] WARNING: runs of unequal length; every measure uses "
            f"{window.describe()}; the suites are not measured")
    log(f"[report] matched window: {window.describe()}")

    # diversity, on the common window (generation and evaluations axes)
    cut = {m: [matching.curve_in_window(r.diversity_curve(), end) for r in rs]
           for m, rs in groups.items()}
    curves = {m: [(g, d) for g, _, d in cs] for m, cs in cut.items()}
    eval_curves = {m: [(e, d) for _, e, d in cs] for m, cs in cut.items()}
    final_div = {m: np.array([_diversity_at(r, end) for r in rs]) for m, rs in groups.items()}
    mean_div = {m: np.array([matching.mean_in_window(g, d, end) for g, _, d in cs])
                for m, cs in cut.items()}
    switches = {str(r.path): matching.tracked_switch(r.history) for r in runs}

    # feature maps
    grids = {m: [] for m in groups}
    bodies = {}
    for m, rs in groups.items():
        for r in rs:
            legs, fit, gen = r.history.bodies()
            keep = gen <= end
            legs, fit, gen = legs[keep], fit[keep], gen[keep]
            grids[m].append(feature_maps.qd_grid(legs, fit, cfg.grid_bins))
            if r is rs[0]:
                bodies[m] = (r.label, legs, fit, gen, grids[m][-1])
    quality = quality_threshold([gr for gs in grids.values() for gr in gs], cfg.quality_fraction)
    good_cells = {m: np.array([gr.filled(quality) for gr in gs]) for m, gs in grids.items()}
    late_cov = {m: np.array([_late_coverage(r, cfg, end) for r in rs])
                for m, rs in groups.items()}

    # generalisation: final populations, so only for runs of one length
    gen_data, loc_data, scoring_log = {}, {}, []
    if suites_missing is None:
        gen_data, loc_data, scoring_log = score_suites(
            groups, eval_fn_for, cfg, log, out / SCORES_DIR if cfg.store_scores else None)

    cmp = {
        "final_diversity": _compare_groups({"final": final_div}),
        "mean_diversity": _compare_groups({"mean": mean_div}),
        "qd_good_cells": _compare_groups({"good cells": good_cells}),
        "late_coverage": _compare_groups({"late coverage": late_cov}),
        "generalisation": _compare_groups(gen_data),
        "local_generalisation": _compare_groups(loc_data),
    }
    found = findings.findings(cmp, suites_missing, (end, matching.late_start(end, cfg.late_fraction)),
                              present=set(groups))

    # figures
    figs = {}
    figs["diversity_over_generations.png"] = figures.diversity_over_generations(
        curves, eval_curves, f"matched window: {window.describe()}")
    figs["final_diversity.png"] = figures.boxplots_with_stars(
        {"final population": final_div}, {"final population": cmp["final_diversity"]["final"]},
        "Morphological diversity of the final populations", "diversity (mean L1, px)")
    figs["feature_maps.png"] = figures.feature_map_figure(bodies)
    if suites_missing is None:
        figs["generalisation.png"] = figures.boxplots_with_stars(
            gen_data, cmp["generalisation"], "Unseen environments (global suite)", "score",
            xlabel="category (features above threshold)")
        figs["local_generalisation.png"] = figures.boxplots_with_stars(
            {f"{k}": v for k, v in loc_data.items()},
            {f"{k}": v for k, v in cmp["local_generalisation"].items()},
            "Own environments mutated k times (local suites)", "score", xlabel="mutations k")
    strip_info = {}
    if strips:
        figs["morphology_strip.png"], strip_info = _strips(groups, cfg, end)
    for name, fig in figs.items():
        figures.save(fig, out / name)
    lineage_pics = _lineage_pictures(groups, out, log) if cfg.lineage else []
    clip_files = _walker_clips(groups, out, cfg, log)

    results = {
        "created": datetime.datetime.now().isoformat(timespec="seconds"),
        "runs": [{"path": str(r.path), "method": r.method, "seed": r.seed, "preset": r.preset,
                  "fake_eval": r.fake_eval, "generations": r.generations,
                  "evaluations": r.metrics[-1]["evaluations"] if r.metrics else 0,
                  "evaluations_at_window_end": _evaluations_at(r, end),
                  "tracked_switch": switches[str(r.path)], "environments": r.environments()}
                 for r in runs],
        "window": {"start": 0, "end": end, "equal_length": window.equal,
                   "text": window.describe(), "suites_missing": suites_missing},
        "config": jsonable(dataclasses.asdict(cfg)),
        "final_diversity": final_div, "mean_diversity": mean_div,
        "qd_quality_threshold": quality, "qd_good_cells": good_cells,
        "late_coverage": late_cov,
        "generalisation": {c: {m: v for m, v in d.items()} for c, d in gen_data.items()},
        "local_generalisation": {k: {m: v for m, v in d.items()} for k, d in loc_data.items()},
        "comparisons": {k: {g: [_comparison_json(c) for c in cs] for g, cs in v.items()}
                        for k, v in cmp.items()},
        "scoring": scoring_log, "findings": found, "strips": strip_info,
        "lineage": lineage_pics, "clips": clip_files,
    }
    (out / "results.json").write_text(json.dumps(jsonable(results), indent=1))
    (out / "report.md").write_text(findings.markdown(results, runs, groups, cfg,
                                                          [n for n in FIGURES if n in figs]))
    log(f"[report] wrote {len(figs)} figures, report.md and results.json to {out}")
    results["figures"] = figs
    return results


def quality_threshold(grids, fraction: float) -> float:
    """The QD "good cell" threshold: ``fraction`` of the way from the worst to the best filled cell
    of any of ``grids`` (NaN when no cell is filled); a fraction of the best alone would sit above
    every cell when all fitness is negative."""
    cells = np.concatenate([gr.best[np.isfinite(gr.best)].ravel() for gr in grids] or [[]])
    if not cells.size:
        return float("nan")
    lo, hi = float(cells.min()), float(cells.max())
    return lo + fraction * (hi - lo)


def _lineage_pictures(groups, out: Path, log) -> list[dict]:
    """lineage_<method>-seed<s>.png for every POET run with a lineage.json."""
    from poetjax.analysis import lineage

    pics = []
    for m, rs in groups.items():
        for r in rs:
            path = Path(r.path) / runfiles.LINEAGE_FILE
            if not m.startswith("poet") or not path.exists():
                continue
            name = f"lineage_{m}-seed{r.seed}.png"
            lin = json.loads(path.read_text())
            figures.save(lineage.figure(lin, r.label), out / name)
            pics.append({"run": str(r.path), "method": m, "file": name,
                         "environments": len(lin["environments"]), "annecs": lin["annecs"]})
    if pics:
        log(f"[report] drew the environment lineage of {len(pics)} POET run(s)")
    return pics


def _walker_clips(groups, out: Path, cfg, log) -> list[dict]:
    """walker_<method>.gif: the best walker of (up to ``cfg.clip_populations`` of) the
    populations of each method's first run, in their own environments (``poetjax.clips``)."""
    if cfg.clip_steps == 0:
        return []
    from poetjax import clips

    made = []
    log(f"[report] walker clips: rolling out the best walkers on the real physics (the first "
        f"traces and compiles the physics step: 20-40 s on a CPU, less from the compilation cache)")
    for m, rs in groups.items():
        r = rs[0]
        n = len(clips.populations(r.final, r.method))
        steps = r.max_steps if cfg.clip_steps is None else min(int(cfg.clip_steps), r.max_steps)
        name = f"walker_{m}.gif"
        res = clips.best_walkers_clip(r.final, r.method, out / name, r.max_steps, steps=steps,
                                      title=r.label, limit=cfg.clip_populations)
        made.append({"run": str(r.path), "method": m, "file": name, "frames": res["frames"],
                     "segments": res["segments"]})
        log(f"[report] {name}: {res['frames']} frames, the best walker of "
            f"{len(res['segments'])} of the {n} population/environment(s) of {r.label}")
    return made


def _strips(groups, cfg, end: int):
    from poetjax import render  # lazy: imports the walker geometry

    images, labels, info = [], [], {}
    for m, rs in groups.items():
        r = rs[0]
        every = figures.strip_every(min(r.generations, end), cfg.strip_every)
        best = _best_per_generation(r, every, end)
        if not best:
            continue
        f = render.morphology_strip([b[1] for b in best],
                                    labels=[f"g{g}" + (f" {fit:.0f}" if np.isfinite(fit) else "")
                                            for g, _, fit in best])
        images.append(figures.to_image(f))
        labels.append(f"{r.label}: best body of the {'flat pair' if m == 'poet' else 'population'}"
                      f" every {every} generations (label: generation, fitness)")
        info[m] = {"run": str(r.path), "every": every, "generations": [b[0] for b in best],
                   "legs": [b[1].tolist() for b in best], "fitness": [b[2] for b in best]}
    return figures.image_rows(images, labels), info
