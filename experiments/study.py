"""`python -m experiments.study`: run (or resume) the paper's study: N seeds of Static, RRI, POET.

Usage::

    python -m experiments.study --seeds 2 --preset smoke --out runs/study_smoke
    python -m experiments.study --seeds 10 --preset paper --out runs/study      # the paper (a GPU)
    python -m experiments.report runs/study --out runs/study/report             # then the figures

What a study does is ``poetjax.run.study`` (rerunning the command continues it; ``OUT/study.json``
times every run). Flags: ``--seeds N`` (seeds 0..N-1) or ``--seed-list 3,4``; ``--methods
static,rri,poet`` (``<method>-<optimizer>``, e.g. ``poet-es``, for an optimiser variant);
``--preset``; ``--generations`` (every run's length; default the preset's, the same for every
method, so the study compares equal-age populations); ``--budget`` (an optional total evaluation
cap per run: it can end POET, whose extra pairs cost evaluations, earlier than the others; the
report then flags the unequal lengths); ``--out``; ``--report`` (also write ``OUT/report``);
``--set FIELD=VALUE`` (every run); ``--devices``; ``--evaluation {physics,stand-in}``
(``--fake-eval``: stand-in).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from poetjax import devices, stand_in
from poetjax.run import presets, study


def _seeds(args) -> list[int]:
    if args.seed_list:
        return [int(s) for s in args.seed_list.split(",") if s.strip()]
    if args.seeds < 1:
        raise SystemExit(f"--seeds = {args.seeds} must be >= 1")
    return list(range(args.seeds))


def main(argv=None) -> list[Path]:
    ap = argparse.ArgumentParser(prog="python -m experiments.study",
                                 description="Run (or resume) Static, RRI and POET for N seeds.")
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (default 10, the paper's)")
    ap.add_argument("--seed-list", type=str, default=None, help="explicit seeds, e.g. 3,4")
    ap.add_argument("--methods", type=str, default=",".join(study.STUDY_METHODS))
    ap.add_argument("--preset", choices=presets.PRESETS, default="paper")
    ap.add_argument("--budget", type=int, default=None)
    ap.add_argument("--generations", type=int, default=None)
    ap.add_argument("--out", type=str, default="runs/study")
    ap.add_argument("--report", action="store_true", help="write OUT/report at the end")
    ap.add_argument("--devices", type=int, default=None, metavar="N",
                    help="devices each run's evaluations are split over (default: on a CPU one "
                         "host device per core; resumed runs keep their recorded count)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a config field for every run (as the run programs' --set; repeatable; "
                         "a resumed run must match it)")
    ap.add_argument("--evaluation", choices=stand_in.EVALUATIONS, default=None,
                    help="physics (default) or stand-in (poetjax.stand_in) for every new run")
    ap.add_argument("--fake-eval", action="store_true", help="the same as --evaluation stand-in")
    args = ap.parse_args(argv)
    if args.devices is not None and args.devices < 1:
        raise SystemExit(f"--devices = {args.devices} is invalid: must be an int >= 1")
    devices.use_all_cores(args.devices)  # before jax starts: every run of the study shares it
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    study.check_methods(methods)
    dirs = study.run(args.out, _seeds(args), methods, args.preset, args.budget, args.generations,
                     args.devices, args.set, "stand-in" if args.fake_eval else args.evaluation)
    if args.report:
        from experiments import report
        report.main([str(d) for d in dirs] + ["--out", str(Path(args.out) / "report")])
    return dirs


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1:])
