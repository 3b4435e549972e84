"""The suites' scores of a study's runs: each run's tracked final population in the global suite
(generalisation, the paper's Fig. 6) and every final population in mutations of its own
environments (local generalisation, Fig. 7), one batched call per run and suite.

``score_suites(groups, eval_fn_for, cfg, log, store_dir)`` scores them (``scoring``), each run's
scores kept in ``store_dir`` (``score_store``: ``<run>.global.npz``, ``<run>.local.npz``), so a
report killed midway, or run again, or run ahead on finished runs, scores only what it does not
hold. ``cfg`` is the report's config (``report.ReportConfig``): its ``suite``, ``local_counts``,
``local_per_class``, ``eval_seed`` and ``env_batch`` decide the scores.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from poetjax import stand_in
from poetjax.analysis import matching, rundirs, scoring, suites
from poetjax.durations import fmt_duration

SCORES_DIR = "scores"  # REPORT/scores/<run>.<suite>.npz: each run's suite scores (score_store)


def _cat_envs(envs_list):
    return jax.tree.map(lambda *xs: np.concatenate(xs), *envs_list)


def _score(store, key, weights, legs, envs, eval_fn, cfg):
    """(scores, source): ``scoring.score_in_envs``, through the file ``store`` when given."""
    if store is None:
        return scoring.score_in_envs(key, weights, legs, envs, eval_fn, cfg.env_batch), "scored"
    return scoring.score_in_envs_stored(store, key, weights, legs, envs, eval_fn, cfg.env_batch)


def _generalisation(run, suite_envs, eval_fn, cfg, store=None) -> tuple[dict, str]:
    """({category: scores (per_category,)}, source) of the run's tracked final population."""
    w, legs, _ = run.tracked_population()
    flat = _cat_envs([suite_envs[c] for c in suites.CATEGORIES])
    e = len(flat.roughness)
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.eval_seed), 1)
    s, source = _score(store, key, np.broadcast_to(w, (e,) + w.shape),
                       np.broadcast_to(legs, (e,) + legs.shape), flat, eval_fn, cfg)
    per = cfg.suite.per_category
    return {c: s[i * per:(i + 1) * per] for i, c in enumerate(suites.CATEGORIES)}, source


def _local(run, eval_fn, cfg, store=None) -> tuple[dict, str]:
    """({mutations k: scores (local_per_class,)}, source) of the run's final populations in
    their own environments mutated k times."""
    envs, pop_index = run.own_environments()
    w_all, l_all = run.populations()
    suite = suites.local_suite(envs, cfg.local_counts, cfg.local_per_class)
    flat = _cat_envs([suite[k][0] for k in cfg.local_counts])
    pops = np.concatenate([pop_index[suite[k][1]] for k in cfg.local_counts])
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.eval_seed), 2)
    s, source = _score(store, key, w_all[pops], l_all[pops], flat, eval_fn, cfg)
    n = cfg.local_per_class
    return {int(k): s[i * n:(i + 1) * n] for i, k in enumerate(cfg.local_counts)}, source


def run_eval_fn(run: rundirs.Run):
    """The EvalFn a run's populations are scored with: the run's own evaluation (its horizon and
    rollouts; ``poetjax.stand_in``), its walkers split over every device."""
    return stand_in.eval_fn_for(run.evaluation, run.rollouts, run.max_steps, jax.device_count())


def score_suites(groups, eval_fn_for, cfg, log=print, store_dir=None):
    """Score every run's tracked final population in the global suite and every final population
    in its own local suite: ({category: {method: scores}}, {k: {method: scores}}, [one record per
    run and suite: run, suite, source, seconds]). The suites score FINAL populations, so the runs
    must have one length (ValueError naming them otherwise). ``store_dir``: each run's scores are
    kept there (``<run>.global.npz``, ``<run>.local.npz``; ``score_store``), so a report that is
    killed or run again loads what it scored and scores the rest."""
    matching.require_equal_length([r for rs in groups.values() for r in rs],
                                  "the generalisation suites (scored on final populations)")
    suite_envs = suites.generalisation_suite(cfg.suite)
    gen_scores = {m: [] for m in groups}
    loc_scores = {m: [] for m in groups}
    records = []
    todo = [(m, r) for m, rs in groups.items() for r in rs]
    spent, scored = 0.0, 0
    for i, (m, r) in enumerate(todo):
        fn = eval_fn_for(r)
        log(f"[report] scoring {r.label} ({r.path}) in the global and local suites, run {i + 1} of "
            f"{len(todo)}" + (" (the first scoring traces and compiles the suites' episode "
                              "programs: a minute or more on a CPU, less when the compilation "
                              "cache holds them)" if i == 0 else ""))
        t0 = time.perf_counter()
        for suite, into, measure in (
                ("global", gen_scores, lambda st: _generalisation(r, suite_envs, fn, cfg, st)),
                ("local", loc_scores, lambda st: _local(r, fn, cfg, st))):
            t1 = time.perf_counter()
            store = None if store_dir is None else Path(store_dir) / f"{r.path.name}.{suite}.npz"
            got, source = measure(store)
            into[m].append(got)
            records.append({"run": str(r.path), "suite": suite, "source": source,
                            "seconds": round(time.perf_counter() - t1, 3)})
        took = time.perf_counter() - t0
        fresh = any(rec["source"] != "stored" for rec in records[-2:])
        spent, scored = spent + (took if fresh else 0.0), scored + fresh
        left = len(todo) - i - 1
        eta = f"; ETA {fmt_duration(spent / scored * left)}" if scored and left else ""
        log(f"[report] {r.label}: " + ", ".join(f"{rec['suite']} {rec['source']}"
                                               for rec in records[-2:])
            + f" in {fmt_duration(took)}{eta}")
    gen_data = {c: {m: np.concatenate([s[c] for s in gen_scores[m]]) for m in groups}
                for c in suites.CATEGORIES}
    loc_data = {k: {m: np.concatenate([s[k] for s in loc_scores[m]]) for m in groups}
                for k in cfg.local_counts}
    return gen_data, loc_data, records
