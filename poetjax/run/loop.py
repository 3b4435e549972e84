"""The generation loop: step, records, progress line, checkpoints, signals, preemption.

``loop`` runs generations until every run has reached its generations or spent its budget (either
may be None, not both), each generation's records written whole (``RunDir.record``; a run in
memory writes nothing), a progress line and, every ``checkpoint_every`` generations, a checkpoint.
``Hooks`` let a caller watch or pace it (``poetjax.train``'s ``progress_fn`` is one):
``on_generation(generation, records)`` after every generation (its records, checkpoint and clip
written), ``before_checkpoint(run, generation)`` before every periodic save. SIGINT (Ctrl-C) and
SIGTERM (a cluster's preemption) save a checkpoint of the last complete generation and exit with
status 128 + the signal's number; with several processes SIGTERM is jax.distributed's preemption
notice, so every process saves the same one.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import time
from typing import Callable

import jax

from poetjax import runfiles
from poetjax.durations import fmt_duration
from poetjax.run import processes, watchdog

LONG_RUN_S = 15 * 60


@dataclasses.dataclass
class Hooks:
    """Callbacks of the loop (None: not called)."""

    on_generation: Callable[[int, list], None] | None = None  # (generation, [metrics record])
    before_checkpoint: Callable[[object, int], None] | None = None  # (RunDir, generation)


def reached(mod, state, budget, generations) -> str | None:
    """The limit ``state`` has reached (``"generations"`` first, then ``"budget"``), or None."""
    if generations is not None and int(state.generation) >= generations:
        return "generations"
    if budget is not None and int(mod.evaluations(state)) >= budget:
        return "budget"
    return None


def _fmt(x, spec=".2f") -> str:
    x = float(x)
    return format(x, spec) if math.isfinite(x) else str(x)


class Interrupted(Exception):
    """SIGINT or SIGTERM (a cluster's preemption) arrived: save a checkpoint and stop."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class Signals:
    """SIGINT / SIGTERM handlers for the generation loop. A signal raises ``Interrupted`` at once,
    except inside ``protect()`` (writing a generation's records or a checkpoint), where it is held
    until the write is complete, so the run files always describe one generation."""

    def __init__(self, signums=(signal.SIGINT, signal.SIGTERM)):
        self.pending, self.depth, self.old, self.signums = None, 0, {}, tuple(signums)

    def __enter__(self):
        for s in self.signums:
            try:
                self.old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread: leave the handlers alone
                pass
        return self

    def __exit__(self, *exc):
        for s, h in self.old.items():
            signal.signal(s, h)
        return False

    def _handle(self, signum, frame):
        if self.pending is None:
            self.pending = signum
        if self.depth == 0:
            raise Interrupted(signum)

    def protect(self):
        signals = self

        class _Guard:
            def __enter__(self):
                signals.depth += 1

            def __exit__(self, *exc):
                signals.depth -= 1
                if signals.depth == 0 and signals.pending is not None and exc[0] is None:
                    raise Interrupted(signals.pending)
                return False

        return _Guard()


def _preempted(gen: int, ctx: dict) -> bool:
    """Several processes: whether jax.distributed's preemption notice (SIGTERM to any process) asks
    every process to stop at this generation (``multihost_utils.reached_preemption_sync_point``,
    orbax's preemption mechanism), so that they all save the same one."""
    if not processes.multi() or ctx.get("no_preemption_sync"):
        return False
    from jax.experimental import multihost_utils as mu

    try:
        return bool(mu.reached_preemption_sync_point(int(gen)))
    except RuntimeError:  # the preemption service is not running in this jax.distributed setup
        ctx["no_preemption_sync"] = True
        return False


@dataclasses.dataclass
class Batch:
    """The runs one loop advances together and how to read each one's slice of the state:
    ``views(host_state) -> [state per run]``, ``pick(metrics, i) -> run i's metrics``. ``say``:
    this process prints (process 0); ``files``: the runs have run directories (not in memory)."""

    mod: object  # the methods.METHODS entry
    runs: list  # rundir.RunDir, one per seed
    views: Callable
    pick: Callable
    batched: bool
    say: bool = True
    files: bool = True

    @property
    def method(self) -> str:
        return self.mod.name


def loop(batch: Batch, state, step, budget, generations, options: dict,
         render_every: int | None = None, hooks: Hooks = Hooks()):
    """Generations until every run has reached ``generations`` or spent its ``budget``; a batched
    run's seeds advance in lockstep (a finished seed's slot is ignored). Returns the last state."""
    # several processes: SIGTERM is left to jax.distributed's preemption notifier (``_preempted``)
    with Signals((signal.SIGINT,) if processes.multi() else (signal.SIGINT, signal.SIGTERM)) as sig:
        return _loop_body(batch, state, step, budget, generations, options, render_every, hooks,
                          sig)


def _loop_body(b: Batch, state, step, budget, generations, options, render_every, hooks, sig):
    method, mod, runs = b.method, b.mod, b.runs
    host = processes.to_host(state)
    gen = int(host.generation if host.generation.ndim == 0 else host.generation[0])
    steps_here, t_first_done, evals_first_done, estimated = 0, None, None, False
    per_run = b.views(host)
    sync = {}
    # a CPU run with files, in one process: a step that uses no CPU for $POETJAX_WATCHDOG_S ends
    # the process, to be resumed (a run in memory has nothing to resume from; several processes
    # wait on each other's collectives, where one process's hang is the others' too; on an
    # accelerator the host idles while the device computes)
    watched = b.files and not processes.multi() and jax.default_backend() == "cpu"
    dog = watchdog.Watchdog(watchdog.window_from_env() if watched else 0.0,
                            _resume_hint(b) if watched else "")
    try:
        while True:
            if _preempted(gen, sync):
                raise Interrupted(signal.SIGTERM)
            for r, s in zip(runs, per_run):
                why = reached(mod, s, budget, generations)
                if not r.done and why is not None:
                    r.finish(s, why)
            if all(r.done for r in runs):
                break
            t0 = time.perf_counter()
            with dog.armed():
                new_state, metrics = step(state)
                metrics = jax.device_get(processes.to_host(metrics))
                new_host = processes.to_host(new_state)
            dt = time.perf_counter() - t0
            with sig.protect():  # the generation's records are written whole, or not at all
                state, host = new_state, new_host
                per_run = b.views(host)
                recs = [(r, r.record(s, b.pick(metrics, i), dt))
                        for i, (r, s) in enumerate(zip(runs, per_run)) if not r.done]
            gen = int(recs[0][1]["generation"])
            steps_here += 1
            now = time.perf_counter()
            evals = min(int(rec["evaluations"]) for _, rec in recs)
            if steps_here == 1:
                t_first_done, evals_first_done = now, evals
                eta = math.nan
            else:
                rate = (evals - evals_first_done) / max(now - t_first_done, 1e-9)
                left_e = (math.inf if budget is None
                          else max(budget - evals, 0) / max(rate, 1e-9))
                gen_rate = (steps_here - 1) / max(now - t_first_done, 1e-9)
                left_g = (math.inf if generations is None
                          else max(generations - gen, 0) / max(gen_rate, 1e-9))
                eta = min(left_e, left_g)
                if not estimated and b.say:
                    estimated = True
                    print(f"[{method}] estimated duration: ~{fmt_duration(eta)} more "
                          f"({rate * len(recs):.0f} evaluations/s after compilation, backend "
                          f"{jax.default_backend()})", flush=True)
                    if eta > LONG_RUN_S and jax.default_backend() == "cpu":
                        print(f"[{method}] this is a long run on a CPU; a GPU, a smaller preset "
                              f"(quick, smoke) or --generations shortens it", flush=True)
            if b.say:
                print(progress_line(b, metrics, recs, budget, generations, dt, eta), flush=True)
            if b.files and gen % int(options["checkpoint_every"]) == 0:
                with sig.protect():
                    for r, s in zip(runs, per_run):
                        if not r.done:
                            if hooks.before_checkpoint is not None and r.write:
                                hooks.before_checkpoint(r, gen)
                            r.save(s)
            if render_every and gen % int(render_every) == 0 and runs[0].write:
                _render_clips(method, runs, per_run, gen)  # a signal may cut a clip, not the run
            if hooks.on_generation is not None:
                hooks.on_generation(gen, [rec for _, rec in recs])
    except (KeyboardInterrupt, Interrupted) as e:
        signum = e.signum if isinstance(e, Interrupted) else signal.SIGINT
        sig.depth += 1  # a second signal during the save is held, not raised
        for r, s in zip(runs, per_run):
            if not r.done and r.write:
                r.save(s)
                r.close()
        name = signal.Signals(signum).name
        gen = int(per_run[0].generation)
        if not b.files:
            print(f"\n[{method}] {name} received at generation {gen} (a run in memory: nothing "
                  f"saved)", flush=True)
            if signum == signal.SIGINT:
                raise KeyboardInterrupt from None
            raise SystemExit(128 + int(signum))
        if b.say:
            print(f"\n[{method}] {name} received: checkpoint saved at generation {gen}; "
                  f"{_resume_hint(b)}", flush=True)
        raise SystemExit(128 + int(signum))
    for r in runs:
        r.close()
    return state


def _resume_hint(b: Batch) -> str:
    return f"resume with --resume {b.runs[0].run_dir.parent if b.batched else b.runs[0].run_dir}"


def progress_line(b: Batch, metrics, recs, budget, generations, dt, eta) -> str:
    """One line per generation: generation (of ``generations``), evaluations (of the budget, if
    any; POET: by kind, training / transfer / minimal criterion), pairs, the generation's best
    fitness (labelled: every generation evaluates its population afresh, so it can fall), ETA
    (a batch: the least-advanced seed's evaluations, the range of pairs, the best over seeds)."""
    method, batched = b.method, b.batched
    gen = int(recs[0][1]["generation"])
    evals = min(int(rec["evaluations"]) for _, rec in recs)
    pairs = sorted({int(rec["active_pairs"]) for _, rec in recs})
    best = max(float(rec["best_fitness"]) if rec["best_fitness"] is not None else -math.inf
               for _, rec in recs) if batched else float(metrics["best_fitness"])
    head = f"gen {gen:5d}" + ("" if generations is None else f"/{generations}")
    if batched:
        head = f"{head} | seeds {len(recs)} running"
        extra = ""
        annecs = "-".join(str(v) for v in sorted({int(rec.get("annecs", 0)) for _, rec in recs}))
    else:
        extra = b.mod.progress(metrics)
        nonfinite = recs[0][1].get("nonfinite")
        if nonfinite:
            extra = f"{extra + ' | ' if extra else ''}non-finite episodes {nonfinite}"
        annecs = str(int(metrics.get("annecs", 0)))
    pairs_txt = str(pairs[0]) if len(pairs) == 1 else f"{pairs[0]}-{pairs[-1]}"
    evals_txt = f"evals {evals}" + ("" if budget is None else
                                    f"/{budget} ({100.0 * evals / budget:5.1f}%)")
    kinds = recs[0][1].get("evaluations_by_kind")
    if not batched and method == "poet" and kinds:
        evals_txt += (f" (train {kinds['training']}, transfer {kinds['transfer']}, "
                      f"MC {kinds['mc']})")
    return (f"[{method}] {head} | {evals_txt} | pairs {pairs_txt} | best this gen {_fmt(best)} "
            f"(re-evaluated) | ANNECS {annecs}{' | ' + extra if extra else ''} "
            f"| {dt:.2f} s | ETA {fmt_duration(eta)}")


def _render_clips(method: str, runs, per_run, gen: int) -> None:
    """``render_every``: a clip of the best walker of each population of every run at this
    generation, ``RUN_DIR/clips/gen<G>.gif`` (``poetjax.clips``; real physics, episode keys from
    seed 0 so that clips of successive generations show the same terrains)."""
    from poetjax import clips

    if not getattr(_render_clips, "announced", False):
        _render_clips.announced = True
        print(f"[{method}] clips: rolling out the best walkers on the real physics (the first clip "
              f"traces and compiles the physics step: 20-40 s on a CPU)", flush=True)
    for r, s in zip(runs, per_run):
        if r.done:
            continue
        path = r.run_dir / runfiles.CLIPS_DIR / f"gen{gen:05d}.gif"
        t0 = time.perf_counter()
        res = clips.best_walkers_clip(r.mod.final_arrays(s), method, path,
                                      int(r.config["run"]["max_steps"]),
                                      title=f"{method} generation {gen}")
        print(f"[{method}] clip: {res['frames']} frames of {len(res['segments'])} walker(s) -> "
              f"{res['path']} ({time.perf_counter() - t0:.1f} s)", flush=True)
