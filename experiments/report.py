"""`python -m experiments.report RUN_DIRS... --out REPORT_DIR`: the study's figures and report.md.

Usage::

    python -m experiments.report runs/study/*-seed* --out runs/study/report
    python -m experiments.report runs/study --out report      # a study directory: all its runs

Writes ``poetjax.analysis.report.FIGURES`` (PNGs: diversity over generations, final diversity,
feature maps and QD grids, global and local generalisation, the morphology strip), ``report.md``
(each paper finding: what was measured and whether it holds), ``results.json``, one walker clip
per method (``walker_<method>.gif``: the best walker of its first run's populations, real physics;
``--clip-steps 0`` for none) and the environment lineage of each POET run
(``lineage_<method>-seed<s>.png``). Every flag is checked before any work. Runs made with
``--fake-eval`` are scored with the runner's fake evaluation (and the report says so); real runs
with ``poetjax.evaluate.make_eval_fn(rollouts, max_steps)`` of their own config. Every measure
is taken over one matched generation window (report.md names it); runs of unequal length are
refused (``--allow-unequal``: reported, flagged, without the suites).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from experiments import quiet
from poetjax import devices
from poetjax.analysis import report, suites

# flag -> (smallest value, what it is); each is refused below it before any work
LOWER_BOUNDS = {"per_category": (1, "environments per suite category"),
                "local_per_class": (1, "environments per local class"),
                "grid": (1, "QD grid cells per axis"),
                "strip_every": (1, "generations between strip frames"),
                "env_batch": (1, "environments per chunk, or omitted for all at once"),
                "eval_seed": (0, "a PRNG seed"),
                "devices": (1, "devices"),
                "clip_steps": (0, "env steps per walker clip, 0 for no clips"),
                "clip_populations": (1, "populations per walker clip")}


def check_args(args) -> None:
    """Every flag's value before any work: SystemExit naming the flag, the value and the range."""
    for name, (low, what) in LOWER_BOUNDS.items():
        v = getattr(args, name)
        if v is not None and v < low:
            raise SystemExit(f"--{name.replace('_', '-')} = {v} is invalid: must be an int >= "
                             f"{low} ({what})")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise SystemExit(f"--out = {args.out!r} is invalid: must be a directory (a file of that "
                         f"name exists)")


def eval_fn_for(run):
    """The EvalFn a run's populations are scored with (fake for --fake-eval runs)."""
    if run.fake_eval:
        from experiments.runner import fake_eval_fn
        return fake_eval_fn
    from poetjax.evaluate import make_eval_fn  # lazy: the physics stack
    import jax

    return make_eval_fn(rollouts=run.rollouts, max_steps=run.max_steps,
                        devices=jax.device_count())


def expand(paths) -> list[Path]:
    """Run directories from the arguments: a run directory itself, or a folder of them."""
    out = []
    for p in map(Path, paths):
        if (p / "config.json").exists():
            out.append(p)
        elif p.is_dir():
            subs = sorted(q for q in p.iterdir() if (q / "config.json").exists())
            if not subs:
                raise SystemExit(f"{p}: neither a run directory nor a folder of them")
            out.extend(subs)
        else:
            raise SystemExit(f"{p}: no such run directory")
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m experiments.report",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="run directories (or folders holding them)")
    ap.add_argument("--out", required=True, help="report directory")
    ap.add_argument("--per-category", type=int, default=10, help="environments per suite category")
    ap.add_argument("--local-per-class", type=int, default=10, help="environments per local class")
    ap.add_argument("--grid", type=int, default=20, help="QD grid cells per axis")
    ap.add_argument("--strip-every", type=int, default=40, help="morphology strip interval")
    ap.add_argument("--env-batch", type=int, default=None,
                    help="environments per vmapped chunk when scoring (default: all at once)")
    ap.add_argument("--eval-seed", type=int, default=0, help="rollout keys of the suites")
    ap.add_argument("--devices", type=int, default=None, metavar="N",
                    help="devices the scoring is split over (default: on a CPU one per core)")
    ap.add_argument("--allow-unequal", action="store_true",
                    help="report runs of unequal length anyway (flagged; every measure over the "
                         "common generation window; the suites are not measured)")
    ap.add_argument("--clip-steps", type=int, default=None, metavar="N",
                    help="env steps of each walker clip (default: the run's horizon; 0: no clips)")
    ap.add_argument("--clip-populations", type=int, default=3, metavar="N",
                    help="populations in each method's walker clip (default 3)")
    args = ap.parse_args(argv)
    check_args(args)
    runs = expand(args.runs)  # named errors for missing run directories, before any work
    for d in runs:
        if not (d / "final_population.npz").exists():
            raise SystemExit(f"{d}: no final_population.npz (the run has not finished; resume "
                             f"it with --resume {d})")
    quiet.third_party_warnings()
    devices.use_all_cores(args.devices)
    cfg = report.ReportConfig(suite=suites.SuiteConfig(per_category=args.per_category),
                              local_per_class=args.local_per_class, grid_bins=args.grid,
                              strip_every=args.strip_every, env_batch=args.env_batch,
                              eval_seed=args.eval_seed, allow_unequal=args.allow_unequal,
                              clip_steps=args.clip_steps, clip_populations=args.clip_populations)
    t0 = time.perf_counter()
    try:
        res = report.build(runs, args.out, eval_fn_for, cfg)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    print(f"[report] done in {time.perf_counter() - t0:.0f} s: {Path(args.out) / 'report.md'}")
    for f in res["findings"]:
        print(f"[report]   {f['verdict']:>15}: {f['finding']}")
    return res


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1:])
