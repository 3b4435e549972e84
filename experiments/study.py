"""`python -m experiments.study`: run (or resume) the paper's study: N seeds of Static, RRI, POET.

Usage::

    python -m experiments.study --seeds 2 --preset smoke --out runs/study_smoke
    python -m experiments.study --seeds 10 --preset paper --out runs/study      # the paper (a GPU)
    python -m experiments.report runs/study --out runs/study/report             # then the figures

Each run goes to ``OUT/<method>-seed<s>`` through ``experiments.runner.main`` (the same run
directories as ``python -m experiments.<method>``). Rerunning the command continues the study: a
finished run is skipped, an unfinished one is resumed from its latest checkpoint (``--resume``),
a missing one is started. Runs go seed by seed (seed 0 of every method first), so a partial study
already compares the methods. ``OUT/study.json`` records every run's wall time (this process's
time for it, compilation included), generations and evaluations; ``--report`` also writes the
report to ``OUT/report`` at the end.

Flags: ``--seeds N`` (seeds 0..N-1) or ``--seed-list 3,4``; ``--methods static,rri,poet`` (a method
may carry an optimiser variant, ``<method>-<optimizer>``: ``poet-es`` is POET with OpenAI-ES on the
controller and a fixed body, ``--optimizer es``, in ``OUT/poet-es-seed<s>``);
``--preset {smoke,quick,paper}``; ``--generations`` (every run's length; default the preset's,
the same for every method, so the study compares equal-age populations); ``--budget`` (an optional
total evaluation cap per run: it can end POET, whose extra pairs cost evaluations, earlier than the
others; the report then flags the unequal lengths); ``--out``; ``--report``; ``--set FIELD=VALUE``
(every run, as the run programs' ``--set``); ``--devices``; hidden ``--fake-eval`` (tests).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

from experiments import runner
from poetjax import devices, optimizers

METHODS = ("static", "rri", "poet")


def variant(m: str) -> tuple[str, str | None]:
    """``"poet-es"`` -> ``("poet", "es")``; ``"poet"`` -> ``("poet", None)`` (the default GA)."""
    base, _, opt = m.partition("-")
    return base, (opt or None)


def run_dir(out, method: str, seed: int) -> Path:
    return Path(out) / f"{method}-seed{seed}"


def status(path: Path) -> str:
    """'missing', 'finished' or 'unfinished' (has a config but did not reach its generations /
    budget, or has no final population)."""
    if not (path / "config.json").exists():
        return "missing"
    if not (path / "final_population.npz").exists():
        return "unfinished"
    cfg = json.loads((path / "config.json").read_text())
    last = None
    mpath = path / "metrics.jsonl"
    if mpath.exists():
        for line in mpath.read_text().splitlines():
            try:
                last = json.loads(line)
            except ValueError:
                break
    if last is None:
        return "unfinished"
    cap = (cfg.get("options") or {}).get("generations")
    budget = cfg["config"].get("budget")
    if (budget is not None and last["evaluations"] >= budget) or (cap is not None and
                                                                  last["generation"] >= cap):
        return "finished"
    return "unfinished"


def _parse_seeds(args) -> list[int]:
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
    ap.add_argument("--methods", type=str, default=",".join(METHODS))
    ap.add_argument("--preset", choices=runner.PRESETS, default="paper")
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
    ap.add_argument("--fake-eval", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.devices is not None and args.devices < 1:
        raise SystemExit(f"--devices = {args.devices} is invalid: must be an int >= 1")
    devices.use_all_cores(args.devices)  # before jax starts: every run of the study shares it
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        base, opt = variant(m)
        if base not in runner.METHODS:
            raise SystemExit(f"--methods: unknown method {m!r} (one of {sorted(runner.METHODS)}, "
                             f"optionally with -<optimizer>, e.g. poet-es)")
        if opt is not None and opt not in optimizers.NAMES:
            raise SystemExit(f"--methods: unknown optimizer in {m!r} (one of "
                             f"{optimizers.NAMES})")
    seeds = _parse_seeds(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "study.json"
    log = json.loads(log_path.read_text()) if log_path.exists() else {"runs": {}}
    dirs = []
    t_study = time.perf_counter()
    for seed in seeds:
        for m in methods:
            d = run_dir(out, m, seed)
            dirs.append(d)
            st = status(d)
            if st == "finished":
                print(f"[study] {d}: finished, skipped", flush=True)
                continue
            if st == "missing":
                argv_run = ["--preset", args.preset, "--seed", str(seed), "--out", str(d)]
                if args.budget is not None:
                    argv_run += ["--budget", str(args.budget)]
                if args.fake_eval:
                    argv_run += ["--fake-eval"]
                if args.devices is not None:
                    argv_run += ["--devices", str(args.devices)]
                if variant(m)[1] is not None:
                    argv_run += ["--optimizer", variant(m)[1]]
            else:
                print(f"[study] {d}: unfinished, resuming", flush=True)
                argv_run = ["--resume", str(d)]
            if args.generations is not None:
                argv_run += ["--generations", str(args.generations)]
            for item in args.set:
                argv_run += ["--set", item]
            t0 = time.perf_counter()
            runner.main(variant(m)[0], argv_run)
            dt = time.perf_counter() - t0
            metrics = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()
                       if x.strip()]
            entry = log["runs"].get(d.name, {"seconds": 0.0})
            entry.update(method=m, seed=seed, preset=json.loads(
                (d / "config.json").read_text())["run"]["preset"],
                seconds=round(entry.get("seconds", 0.0) + dt, 2), backend=jax.default_backend(),
                device=str(jax.devices()[0].device_kind), generations=metrics[-1]["generation"]
                if metrics else 0, evaluations=metrics[-1]["evaluations"] if metrics else 0)
            log["runs"][d.name] = entry
            log_path.write_text(json.dumps(log, indent=1))
            print(f"[study] {d}: {dt:.0f} s", flush=True)
    print(f"[study] {len(dirs)} runs in {out} ({time.perf_counter() - t_study:.0f} s this call)",
          flush=True)
    if args.report:
        from experiments import report
        report.main([str(d) for d in dirs] + ["--out", str(out / "report")])
    return dirs


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1:])
