"""One run end to end: options -> plan -> states -> ``loop.loop`` -> ``Trained`` (what
``poetjax.train`` and the run programs do; ``poetjax.run.train`` builds the options).

``start(method, args, hooks, files)`` takes a METHODS entry and the options namespace of
``flags.parser``. Every option and every field of a resumed config.json is validated before any
work (SystemExit naming the field, the value and the allowed range); the run directory must be
writable and have room for a checkpoint. On resume the newest checkpoint that passes every check
is used (newer refused ones are quarantined); a run killed before its first checkpoint starts
over. A write failure mid-run (disk full, read-only) stops the run with a message naming the path
and the latest complete checkpoint, from which ``--resume`` continues. The result of a resumed
run is bit-identical to an uninterrupted one. ``files=False``: a run in memory, no run directory.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax

from poetjax import checkpoint, compile_cache, programs, quiet, runfiles, stand_in
from poetjax.run import loop, overrides, processes, resume, rundir, validate
from poetjax.run.presets import method_key


class Trained(tuple):
    """``(state, records)``, unpackable as a pair: the final state and this call's metrics.jsonl
    records (a batch of seeds: one list per seed). Beside them: ``run_dir`` (None in memory),
    ``config`` (the config.json dict) and ``cfg`` (the method's config dataclass)."""

    def __new__(cls, state, records, run_dir, config, cfg):
        t = super().__new__(cls, (state, records))
        t.run_dir, t.config, t.cfg = run_dir, config, cfg
        return t


def pacing(name: str, delay: float, hooks: loop.Hooks | None = None) -> loop.Hooks:
    """``--step-delay``: ``hooks`` plus a sleep of ``delay`` s after every generation and a line
    before every checkpoint save (``checkpoint saving: generation G``), so a test can kill a run
    in a save."""
    inner = hooks or loop.Hooks()

    def on_generation(gen, recs):
        if inner.on_generation is not None:
            inner.on_generation(gen, recs)
        time.sleep(delay)

    def announce(run, gen):
        if inner.before_checkpoint is not None:
            inner.before_checkpoint(run, gen)
        print(f"[{name}] checkpoint saving: generation {gen}", flush=True)

    return loop.Hooks(on_generation=on_generation, before_checkpoint=announce)


def start(method, args, hooks: loop.Hooks | None = None, files: bool = True) -> Trained:
    """Run ``method`` (a METHODS entry) with parsed options ``args``. Invalid options or a damaged
    / mismatching run directory stop it before any work with a message naming the field; a
    failure to write the run directory mid-run stops it naming the path (what was saved before is
    intact)."""
    ctx: dict = {}
    try:
        return _start(method, args, ctx, hooks, files)
    except (checkpoint.CheckpointSaveError, OSError) as e:
        run_dir = ctx.get("run_dir")
        if run_dir is None:
            raise
        for ck in ctx.get("cks", []):
            try:
                ck.close()
            except Exception:  # noqa: BLE001 - best effort; the message matters
                pass
        if isinstance(e, OSError):
            what = runfiles.describe_os_error(e) + (f" ({e.filename})" if e.filename else "")
        else:
            what = str(e)
        steps = runfiles.committed_steps(run_dir)
        name = method.name
        raise SystemExit(
            f"[{name}] stopped: cannot write to the run directory: {what}\n"
            f"[{name}] nothing saved before is lost: the latest complete checkpoint is "
            f"{'generation ' + str(steps[-1]) if steps else 'none'} in "
            f"{run_dir / runfiles.CHECKPOINT_DIR}; free disk space / make {run_dir} writable "
            f"and continue with --resume {run_dir}") from None


def _check(method, args, files: bool) -> None:
    """Fold ``--config`` / ``--set`` / ``overrides`` into ``args`` and check every option (naming
    the item a refused value came from)."""
    overrides.apply_to_args(method, args)
    try:
        validate.resolve_evaluation(args)
        validate.check_args(args)
        if not files and args.render_every is not None:
            raise validate.invalid("render_every", args.render_every,
                                   "omitted for a run in memory (clips go to RUN_DIR/clips: give "
                                   "out=DIR)")
    except SystemExit as e:
        msg = str(e.code)
        for key, src in (args.override_sources or {}).items():
            if msg.startswith("--" + key.replace("_", "-") + " "):
                raise SystemExit(f"{src}: {msg}") from None
        raise


def _agents(cfg) -> str:
    """The agent optimiser for the start line."""
    if cfg.optimizer == "es":
        return f"ES with K = {cfg.es.antithetic_pairs} antithetic pairs (fixed body)"
    return f"P = {cfg.ga.pop_size}"


def _limits_text(budget, generations) -> str:
    """The start line's limits, e.g. "1000 generations, no evaluation cap"."""
    gens = "no generation limit" if generations is None else f"{generations} generations"
    cap = "no evaluation cap" if budget is None else f"budget {budget} evaluations"
    return f"{gens}, {cap} (whichever comes first)" if None not in (budget, generations) else (
        f"{gens}, {cap}")


def _start(m, args, ctx: dict, hooks, files: bool) -> Trained:
    quiet.third_party_warnings()  # only when this process is the program itself
    _check(m, args, files)
    if args.step_delay > 0:
        hooks = pacing(m.name, args.step_delay, hooks)
    want = processes.configure_devices(args)
    compile_cache.enable()
    processes.join(args)
    args.devices = processes.devices_in_force(want)
    say = jax.process_index() == 0
    write = say and files
    plan = processes.share(lambda: resume.plan(m, args, files))
    top, batched = (Path(plan["top"]) if plan["top"] else None), plan["batched"]
    runs = [rundir.RunDir(m, r["dir"], r["config"], r["resume"], ctx, write,
                          name_seed=args.seeds is not None) for r in plan["runs"]]
    cfg, run0 = runs[0].cfg, runs[0].config["run"]
    budget, options = cfg.budget, runs[0].options
    generations = options["generations"]
    if budget is None and generations is None:
        raise SystemExit(f"[{m.name}] the run has no limit: give --generations N")
    evaluation = stand_in.evaluation_of(run0)
    eval_fn = stand_in.eval_fn_for(evaluation, cfg.ga.rollouts, int(run0["max_steps"]),
                                   args.devices)
    states = _states(m, runs, top, batched, write, budget, generations)
    for r, s in zip(runs, states):
        r.start(s)
        if batched and loop.reached(m, s, budget, generations) is not None:
            r.finish(s, loop.reached(m, s, budget, generations))  # finished before the kill

    def result(state):
        records = [r.records for r in runs] if batched else runs[0].records
        return Trained(state, records, top, runs[0].config, cfg)

    live = [i for i, r in enumerate(runs) if not r.done]
    if not live:
        if say:
            print(f"[{m.name}] every seed of {top} had already finished", flush=True)
        return result(states if batched else states[0])
    if say:
        r = runs[live[0]]
        seeds_txt = (f"seed {r.seed}" if not batched else
                     f"{len(live)} seeds {[runs[i].seed for i in live]} in one program")
        where = f"in {top}" if files else "in memory (no run directory)"
        if not any(runs[i].resume for i in live):
            print(f"[{m.name}] new run {where}: preset {run0['preset']}, {seeds_txt}, "
                  f"{_limits_text(budget, generations)}, {_agents(cfg)}, horizon "
                  f"{run0['max_steps']}"
                  f"{' (FAKE evaluation)' if evaluation == 'stand-in' else ''}; backend "
                  f"{jax.default_backend()}, {jax.device_count()} device(s), "
                  f"{jax.process_count()} process(es)", flush=True)
        if m.name == "poet" and cfg.archive_capacity < cfg.archive_bound(generations):
            print(f"[{m.name}] warning: archive_capacity {cfg.archive_capacity} < "
                  f"{cfg.archive_bound(generations)} rows the run could need; admissions stop when "
                  f"it is full", flush=True)
    state, step, batch = _program(m, args, [runs[i] for i in live], [states[i] for i in live],
                                  cfg, eval_fn, batched, say, files)
    state = processes.place(state, m, cfg, args.shard, batched)
    state = loop.loop(batch, state, step, budget, generations, options, args.render_every,
                      hooks or loop.Hooks())
    return result(state)


def _states(m, runs, top: Path | None, batched: bool, write: bool, budget, generations) -> list:
    """The state of every run on process 0: restored (batched: at the newest generation all the
    batch's unfinished seeds have), or initial; then the same on every process."""
    templates = [m.init(method_key(m, r.seed), r.cfg) for r in runs]

    def prepare():
        if write and batched and not top.exists():
            top.mkdir(parents=True)
        if write and batched:
            rundir.prepare_dir(top, any(r.resume for r in runs), runs[0].ctx)
            runfiles.write_json_atomic(top / runfiles.SEEDS_FILE, {
                "method": m.name, "seeds": [r.seed for r in runs],
                "runs": [r.run_dir.name for r in runs]})
        for r, template in zip(runs, templates):
            r.prepare(template)
        return [r.resume for r in runs]

    for r, resumed in zip(runs, processes.share(prepare)):
        r.resume = resumed
    states = [r.restore_newest(t) if write else t for r, t in zip(runs, templates)]
    if batched and write:
        finished = [loop.reached(m, s, budget, generations) is not None for s in states]
        gens = [int(s.generation) for s, f in zip(states, finished) if not f]
        for i, r in enumerate(runs):
            if not finished[i] and int(states[i].generation) != min(gens):
                states[i] = r.restore_at(states[i], min(gens))
    return [processes.broadcast_state(s) for s in states]


def _pieces(m, cfg, state) -> str:
    """What a POET generation's program holds beyond training (its schedule), for the line that
    announces its compilation; "" for a curriculum."""
    if not m.scheduled:
        return ""
    transfer, create, capacity = m.schedule(state, cfg)
    parts = ["transfer"] * transfer + ["environment creation"] * create
    return f" ({', '.join(parts + [f'{capacity} pair slot(s)'])})"


def _announced(m, cfg, step, say: bool):
    """``step`` that says, before a generation whose program this process has not run yet, whether
    it loads the program from the cache or traces and compiles it (the silence that follows)."""
    def run(state):
        how = step.pending(state)
        if say and how is not None:
            text = ("loading it from the cache" if how == "stored" else
                    "tracing and compiling it (30-90 s on a CPU; later starts load it)")
            print(f"[{m.name}] generation {int(state.generation) + 1}'s program"
                  f"{_pieces(m, cfg, state)}: {text} ({compile_cache.directory()})", flush=True)
        return step(state)

    return run


def _program(m, args, runs, states, cfg, eval_fn, batched: bool, say: bool, files: bool):
    """(the state to start from, the generation step, the loop's ``Batch``): a batch of seeds
    stacked (``poetjax.seeds``), a sharded run's traced step, or a lone run's stored programs."""
    if batched:
        from poetjax import seeds

        state = seeds.stack(states)
        step = lambda s: seeds.step(m, s, cfg, eval_fn, args.seed_batching)  # noqa: E731
        views = lambda h: [seeds.unstack(h, i) for i in range(len(runs))]  # noqa: E731
        pick = lambda x, i: jax.tree.map(lambda y: y[i], x)  # noqa: E731
        if say:
            print(f"[{m.name}] generation programs: traced and compiled as each is first needed "
                  f"(30-90 s each on a CPU)", flush=True)
    else:
        state = states[0]
        views = lambda h: [h]  # noqa: E731
        pick = lambda x, i: x  # noqa: E731
    if not batched and (args.shard or processes.multi()):  # sharded: the step follows the layout
        step = lambda s: m.step(s, cfg, eval_fn)  # noqa: E731
        if say:
            print(f"[{m.name}] generation programs: traced and compiled as each is first needed "
                  f"(30-90 s each on a CPU)", flush=True)
    elif not batched:  # one run, one process: stored programs (a second start loads them)
        key = m.name + "|" + json.dumps(runs[0].config["config"], sort_keys=True)
        step = _announced(m, cfg, programs.generation_step(m, cfg, eval_fn, key), say)
    return state, step, loop.Batch(m, runs, views, pick, batched, say, files)
