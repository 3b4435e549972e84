"""`python -m experiments.report RUN_DIRS... --out REPORT_DIR`: the study's figures and report.md.

Usage::

    python -m experiments.report runs/study/*-seed* --out runs/study/report
    python -m experiments.report runs/study --out report      # a study directory: all its runs

Writes ``poetjax.analysis.report.FIGURES`` (PNGs: diversity over generations, final diversity,
feature maps and QD grids, global and local generalisation, the morphology strip), ``report.md``
(each paper finding: what was measured and whether it holds), ``results.json``, one walker clip
per method (``walker_<method>.gif``: the best walker of its first run's populations, real physics;
``--clip-steps 0`` for none) and the environment lineage of each POET run
(``lineage_<method>-seed<s>.png``). Every flag is checked before any work. Each run is scored with
its own evaluation (``poetjax.analysis.suite_scores.run_eval_fn``: the physics of its config, or the
stand-in for ``--evaluation stand-in`` runs, which the report then says). Every measure is taken
over one matched generation window (report.md names it); runs of unequal length are refused
(``--allow-unequal``: reported, flagged, without the suites). Each run's suite scores are kept in
``REPORT_DIR/scores/`` (``poetjax.analysis.score_store``): scoring a study at the cpu preset takes
hours, so a report killed midway, or run again, scores only the runs it does not hold for the same
program, input and machine (delete ``scores/`` to score everything again). ``--scores-only``
scores the given runs into ``REPORT_DIR/scores/`` and writes nothing else: a study's finished
runs can be scored while the others still run, and the full report then loads their scores.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from poetjax import compile_cache, devices, quiet
from poetjax.analysis import report, rundirs, suite_scores, suites

# flag -> (default, smallest value, what it is); each is refused below it before any work
INT_FLAGS = {"per_category": (10, 1, "environments per suite category"),
             "local_per_class": (10, 1, "environments per local class"),
             "grid": (20, 1, "QD grid cells per axis"),
             "strip_every": (40, 1, "generations between strip frames"),
             "env_batch": (None, 1, "environments per chunk, or omitted for all at once"),
             "eval_seed": (0, 0, "a PRNG seed"),
             "devices": (None, 1, "devices"),
             "clip_steps": (None, 0, "env steps per walker clip, 0 for no clips"),
             "clip_populations": (3, 1, "populations per walker clip")}

NONE_DEFAULTS = {"env_batch": "all at once", "devices": "on a CPU one per core",
                 "clip_steps": "the run's horizon"}


def check_args(args) -> None:
    """Every flag's value before any work: SystemExit naming the flag, the value and the range."""
    for name, (_, low, what) in INT_FLAGS.items():
        v = getattr(args, name)
        if v is not None and v < low:
            raise SystemExit(f"--{name.replace('_', '-')} = {v} is invalid: must be an int >= "
                             f"{low} ({what})")
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise SystemExit(f"--out = {args.out!r} is invalid: must be a directory (a file of that "
                         f"name exists)")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m experiments.report",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="run directories (or folders holding them)")
    ap.add_argument("--out", required=True, help="report directory")
    for name, (default, _, what) in INT_FLAGS.items():
        ap.add_argument("--" + name.replace("_", "-"), type=int, default=default,
                        help=f"{what} (default: {NONE_DEFAULTS.get(name, default)})")
    ap.add_argument("--scores-only", action="store_true",
                    help="only score the runs' suites into OUT/scores (nothing else written), for "
                         "a report of more runs to load later")
    ap.add_argument("--allow-unequal", action="store_true",
                    help="report runs of unequal length anyway (flagged; every measure over the "
                         "common generation window; the suites are not measured)")
    args = ap.parse_args(argv)
    check_args(args)
    runs = rundirs.expand(args.runs)  # named errors for missing / unfinished runs, before any work
    quiet.third_party_warnings()
    devices.use_all_cores(args.devices)
    compile_cache.enable()  # a second report loads the suite's and the clips' programs
    cfg = report.ReportConfig(suite=suites.SuiteConfig(per_category=args.per_category),
                              local_per_class=args.local_per_class, grid_bins=args.grid,
                              strip_every=args.strip_every, env_batch=args.env_batch,
                              eval_seed=args.eval_seed, allow_unequal=args.allow_unequal,
                              clip_steps=args.clip_steps, clip_populations=args.clip_populations)
    t0 = time.perf_counter()
    if args.scores_only:
        try:
            recs = report.score_ahead(runs, args.out, suite_scores.run_eval_fn, cfg)
        except ValueError as e:
            raise SystemExit(str(e)) from None
        store = Path(args.out) / suite_scores.SCORES_DIR
        print(f"[report] scores of {len(runs)} run(s) in {store} in "
              f"{time.perf_counter() - t0:.0f} s (" + ", ".join(
                  f"{Path(r['run']).name} {r['suite']} {r['source']}" for r in recs) + ")")
        return {"scoring": recs}
    try:
        res = report.build(runs, args.out, suite_scores.run_eval_fn, cfg)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    print(f"[report] done in {time.perf_counter() - t0:.0f} s: {Path(args.out) / 'report.md'}")
    for f in res["findings"]:
        print(f"[report]   {f['verdict']:>15}: {f['finding']}")
    return res


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1:])
