"""The paper's study as a library: N seeds of Static, RRI and POET, resumable, with a timing log.

Each run goes to ``OUT/<method>-seed<s>`` through ``poetjax.train`` (the same run directories as
``python -m experiments.<method>``). Running the study again continues it: a finished run is
skipped, an unfinished one is resumed from its latest checkpoint, a missing one is started. Runs go
seed by seed (seed 0 of every method first), so a partial study already compares the methods.
``OUT/study.json`` records every run's wall time (this process's time for it, compilation
included; a run stopped by a signal adds its time too), generations and evaluations. A method
may carry an optimiser variant, ``<method>-<optimizer>``: ``poet-es`` is POET with OpenAI-ES on
the controller and a fixed body (``--optimizer es``), in ``OUT/poet-es-seed<s>``.
"""

from __future__ import annotations

import fcntl
import json
import time
from pathlib import Path

import jax

from poetjax import optimizers, runfiles
from poetjax.methods import METHODS
from poetjax.run.train import train

STUDY_METHODS = ("static", "rri", "poet")
LOG_FILE = "study.json"


def variant(m: str) -> tuple[str, str | None]:
    """``"poet-es"`` -> ``("poet", "es")``; ``"poet"`` -> ``("poet", None)`` (the default GA)."""
    base, _, opt = m.partition("-")
    return base, (opt or None)


def check_methods(methods) -> None:
    """Each of ``methods`` is a method, optionally with ``-<optimizer>`` (SystemExit naming it)."""
    for m in methods:
        base, opt = variant(m)
        if base not in METHODS:
            raise SystemExit(f"--methods: unknown method {m!r} (one of {sorted(METHODS)}, "
                             f"optionally with -<optimizer>, e.g. poet-es)")
        if opt is not None and opt not in optimizers.NAMES:
            raise SystemExit(f"--methods: unknown optimizer in {m!r} (one of "
                             f"{optimizers.NAMES})")


def run_dir(out, method: str, seed: int) -> Path:
    return Path(out) / f"{method}-seed{seed}"


def _options(m: str, seed: int, d: Path, st: str, preset: str, budget, generations, devices,
             sets, evaluation) -> dict:
    """``train``'s arguments for run ``d`` (a new run's identity, or ``resume``)."""
    if st == "missing":
        opts = dict(preset=preset, seed=seed, out=d, budget=budget, evaluation=evaluation,
                    devices=devices, optimizer=variant(m)[1])
    else:
        opts = dict(preset=None, seed=None, resume=str(d))
    return dict(opts, generations=generations, set=list(sets) or None)


def _log_run(log_path: Path, d: Path, m: str, seed: int, dt: float) -> None:
    """Add ``dt`` seconds and the run's latest generation and evaluations to ``OUT/study.json``
    (nothing where the run never wrote its config). The log is read again under an exclusive lock
    (``OUT/.study.json.lock``) and only this run's entry changes, so studies of other seeds or
    methods running into the same ``OUT`` at once keep every entry."""
    if not (d / runfiles.CONFIG_FILE).exists():
        return
    metrics = runfiles.read_metrics(d)
    with open(log_path.parent / f".{log_path.name}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        log = json.loads(log_path.read_text()) if log_path.exists() else {"runs": {}}
        entry = log["runs"].get(d.name, {"seconds": 0.0})
        entry.update(method=m, seed=seed, preset=runfiles.read_config(d)["run"]["preset"],
                     seconds=round(entry.get("seconds", 0.0) + dt, 2),
                     backend=jax.default_backend(), device=str(jax.devices()[0].device_kind),
                     generations=metrics[-1]["generation"] if metrics else 0,
                     evaluations=metrics[-1]["evaluations"] if metrics else 0)
        log["runs"][d.name] = entry
        runfiles.write_json_atomic(log_path, log)


def run(out, seeds, methods=STUDY_METHODS, preset: str = "paper", budget: int | None = None,
        generations: int | None = None, devices: int | None = None, sets=(),
        evaluation: str | None = None) -> list[Path]:
    """Run (or continue) every ``method`` x ``seed`` in ``out``; returns the run directories."""
    check_methods(methods)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / LOG_FILE
    dirs = []
    t_study = time.perf_counter()
    for seed in seeds:
        for m in methods:
            d = run_dir(out, m, seed)
            dirs.append(d)
            st = runfiles.status(d)
            if st == "finished":
                print(f"[study] {d}: finished, skipped", flush=True)
                continue
            if st == "unfinished":
                print(f"[study] {d}: unfinished, resuming", flush=True)
            t0 = time.perf_counter()
            try:
                train(variant(m)[0], **_options(m, seed, d, st, preset, budget, generations,
                                                devices, sets, evaluation))
            finally:  # a signal's SystemExit too: the time spent on a run is counted, not lost
                dt = time.perf_counter() - t0
                _log_run(log_path, d, m, seed, dt)
            print(f"[study] {d}: {dt:.0f} s", flush=True)
    print(f"[study] {len(dirs)} runs in {out} ({time.perf_counter() - t_study:.0f} s this call)",
          flush=True)
    return dirs
