"""The paper's study as a library: N seeds of Static, RRI and POET, resumable, with a timing log.

Each run goes to ``OUT/<method>-seed<s>`` through ``poetjax.train`` (the same run directories as
``python -m experiments.<method>``). Running the study again continues it: a finished run is
skipped, an unfinished one is resumed from its latest checkpoint, a missing one is started. Runs go
seed by seed (seed 0 of every method first), so a partial study already compares the methods.
``OUT/study.json`` records every run's wall time (this process's time for it, compilation
included; a run stopped by a signal adds its time too), generations and evaluations; before each
run the study says which run of how many it is, where that run stands and about how long the
runs left take at the seconds per generation study.json has seen (``left_seconds``). A method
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
from poetjax.run import presets
from poetjax.durations import fmt_duration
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


def seconds_per_generation(log: dict) -> dict:
    """{method: seconds per generation} of study.json's runs with generations (their summed
    seconds over their summed generations), and ``"*"``: over every such run."""
    tot: dict = {}
    for e in log.get("runs", {}).values():
        if e.get("generations", 0) > 0:
            for k in (e["method"], "*"):
                s, g = tot.get(k, (0.0, 0))
                tot[k] = (s + float(e["seconds"]), g + int(e["generations"]))
    return {k: s / g for k, (s, g) in tot.items()}


def left_seconds(log: dict, pending) -> float | None:
    """Seconds the ``pending`` runs ((method, generations done, generations to reach), ...) take
    at ``seconds_per_generation(log)``: each method's own rate, else every run's; None before
    any run has a generation."""
    rate = seconds_per_generation(log)
    if not rate:
        return None
    return sum(max(to - done, 0) * rate.get(m, rate["*"]) for m, done, to in pending)


def _standing(d: Path, preset: str, generations) -> tuple[str, int, int]:
    """(status, generations done, generations to reach) of run directory ``d``: ``generations``,
    else a started run's own saved length, else the preset's."""
    st = runfiles.status(d)
    saved = None if st == "missing" else runfiles.read_config(d).get("options", {}).get("generations")
    to = next(g for g in (generations, saved, presets.GENERATIONS[preset]) if g is not None)
    if st == "missing":
        return st, 0, to
    metrics = runfiles.read_metrics(d)
    return st, (metrics[-1]["generation"] if metrics else 0), to


def _say_where(i: int, plan, log_path: Path, preset: str, generations) -> str:
    """The line before run ``i`` of ``plan`` ((method, seed, dir), ...): which run, where it
    stands, and the study's time left."""
    d = plan[i][2]
    stand = [(pm, *_standing(pd, preset, generations)) for pm, _, pd in plan[i:]]
    st, done, to = stand[0][1:]
    what = {"missing": "starting", "unfinished": f"generation {done} of {to}, resuming",
            "finished": "finished, skipped"}[st]
    log = json.loads(log_path.read_text()) if log_path.exists() else {"runs": {}}
    left = left_seconds(log, [(pm, pd, pt) for pm, s, pd, pt in stand if s != "finished"])
    togo = sum(s != "finished" for _, s, _, _ in stand)
    eta = ("" if left is None or st == "finished" else
           f"; about {fmt_duration(left)} left for this call's {togo} run(s) to go, at "
           f"study.json's seconds per generation")
    return f"[study] run {i + 1} of {len(plan)}: {d}: {what}{eta}"


def run(out, seeds, methods=STUDY_METHODS, preset: str = "paper", budget: int | None = None,
        generations: int | None = None, devices: int | None = None, sets=(),
        evaluation: str | None = None) -> list[Path]:
    """Run (or continue) every ``method`` x ``seed`` in ``out``; returns the run directories."""
    check_methods(methods)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / LOG_FILE
    plan = [(m, seed, run_dir(out, m, seed)) for seed in seeds for m in methods]
    dirs = [d for _, _, d in plan]
    t_study = time.perf_counter()
    for i, (m, seed, d) in enumerate(plan):
        st = runfiles.status(d)
        try:
            print(_say_where(i, plan, log_path, preset, generations), flush=True)
        except (OSError, ValueError, KeyError):  # a damaged file is the run's to refuse, not this line's
            print(f"[study] run {i + 1} of {len(plan)}: {d}: {st}", flush=True)
        if st == "finished":
            continue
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
