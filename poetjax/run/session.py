"""One invocation of a run program, end to end: options -> plan -> states -> ``loop.loop``.

``main(method, argv)`` is ``python -m experiments.<method>`` (``flags`` parses ``argv``); ``start
(method, args, hooks)`` takes parsed options. Every option and every field of a resumed
config.json is validated before any work (SystemExit naming the field, the value and the allowed
range); the run directory must be writable and have room for a checkpoint. On resume the newest
checkpoint that passes every check is used (newer refused ones are quarantined); a run killed
before its first checkpoint starts over. A write failure mid-run (disk full, read-only) stops the
run with a message naming the path and the latest complete checkpoint, from which ``--resume``
continues. The result of a resumed run is bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax

from poetjax import checkpoint, compile_cache, programs, quiet, stand_in
from poetjax.methods import METHODS
from poetjax.run import flags, loop, overrides, processes, resume, rundir, validate
from poetjax.run.presets import method_key


def main(method: str, argv=None, hooks: loop.Hooks | None = None) -> Path:
    """Parse ``argv`` (``flags.parser``) and run (or resume) ``method``; returns the run directory
    (for ``--seeds``, the directory holding one run directory per seed)."""
    return start(method, flags.parser(method).parse_args(argv), hooks)


def pacing(method: str, delay: float) -> loop.Hooks:
    """``--step-delay``: sleep ``delay`` s after every generation; announce every checkpoint save
    before it starts (``checkpoint saving: generation G``), so a test can kill a run in a save."""
    def announce(run, gen):
        print(f"[{method}] checkpoint saving: generation {gen}", flush=True)

    return loop.Hooks(on_generation=lambda gen, recs: time.sleep(delay),
                      before_checkpoint=announce)


def start(method: str, args, hooks: loop.Hooks | None = None) -> Path:
    """Run ``method`` with parsed options ``args``. Invalid options or a damaged / mismatching run
    directory stop it before any work with a message naming the field; a failure to write the run
    directory mid-run stops it naming the path (what was saved before is intact)."""
    ctx: dict = {}
    try:
        return _start(method, args, ctx, hooks)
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
            what = checkpoint.describe_os_error(e) + (f" ({e.filename})" if e.filename else "")
        else:
            what = str(e)
        steps = rundir.committed_steps(run_dir)
        raise SystemExit(
            f"[{method}] stopped: cannot write to the run directory: {what}\n"
            f"[{method}] nothing saved before is lost: the latest complete checkpoint is "
            f"{'generation ' + str(steps[-1]) if steps else 'none'} in "
            f"{run_dir / rundir.CHECKPOINT_DIR}; free disk space / make {run_dir} writable "
            f"and continue with --resume {run_dir}") from None


def _check(method: str, args) -> None:
    """Fold ``--config`` / ``--set`` into ``args`` and check every option (naming the ``--set`` /
    ``--config`` item a refused value came from)."""
    overrides.apply_to_args(method, args, METHODS[method].Config)
    try:
        validate.resolve_evaluation(args)
        validate.check_args(args)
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


def _start(method: str, args, ctx: dict, hooks) -> Path:
    quiet.third_party_warnings()  # only when this process is the program itself
    _check(method, args)
    if hooks is None and args.step_delay > 0:
        hooks = pacing(method, args.step_delay)
    want = processes.configure_devices(args)
    compile_cache.enable()
    processes.join(args)
    args.devices = processes.devices_in_force(want)
    write = jax.process_index() == 0
    mod = METHODS[method]
    plan = processes.share(lambda: resume.plan(method, args))
    top, batched = Path(plan["top"]), plan["batched"]
    runs = [rundir.RunDir(method, Path(r["dir"]), r["config"], r["resume"], ctx, write,
                          name_seed=args.seeds is not None) for r in plan["runs"]]
    cfg, run0 = runs[0].cfg, runs[0].config["run"]
    budget, options = cfg.budget, runs[0].options
    generations = options["generations"]
    if budget is None and generations is None:
        raise SystemExit(f"[{method}] the run has no limit: give --generations N")
    evaluation = stand_in.evaluation_of(run0)
    eval_fn = stand_in.eval_fn_for(evaluation, cfg.ga.rollouts, int(run0["max_steps"]),
                                   args.devices)
    states = _states(method, runs, top, batched, write, budget, generations)
    for r, s in zip(runs, states):
        r.start(s)
        if batched and loop.reached(mod, s, budget, generations) is not None:
            r.finish(s, loop.reached(mod, s, budget, generations))  # finished before the kill
    live = [i for i, r in enumerate(runs) if not r.done]
    if not live:
        print(f"[{method}] every seed of {top} had already finished", flush=True)
        return top
    if write:
        r = runs[live[0]]
        seeds_txt = (f"seed {r.seed}" if not batched else
                     f"{len(live)} seeds {[runs[i].seed for i in live]} in one program")
        if not any(runs[i].resume for i in live):
            print(f"[{method}] new run in {top}: preset {run0['preset']}, {seeds_txt}, "
                  f"{_limits_text(budget, generations)}, {_agents(cfg)}, horizon "
                  f"{run0['max_steps']}"
                  f"{' (FAKE evaluation)' if evaluation == 'stand-in' else ''}; backend "
                  f"{jax.default_backend()}, {jax.device_count()} device(s), "
                  f"{jax.process_count()} process(es)", flush=True)
        if method == "poet" and cfg.archive_capacity < cfg.archive_bound(generations):
            print(f"[{method}] warning: archive_capacity {cfg.archive_capacity} < "
                  f"{cfg.archive_bound(generations)} rows the run could need; admissions stop when "
                  f"it is full", flush=True)
    runs = [runs[i] for i in live]
    state, step, batch = _program(method, args, runs, [states[i] for i in live], cfg, eval_fn,
                                  batched, write)
    state = processes.place(state, method, cfg, args.shard, batched)
    loop.loop(batch, state, step, budget, generations, options, args.render_every,
              hooks or loop.Hooks())
    return top


def _states(method, runs, top: Path, batched: bool, write: bool, budget, generations) -> list:
    """The state of every run on process 0: restored (batched: at the newest generation all the
    batch's unfinished seeds have), or initial; then the same on every process."""
    mod = METHODS[method]
    templates = [mod.init(method_key(method, r.seed), r.cfg) for r in runs]

    def prepare():
        if write and batched and not top.exists():
            top.mkdir(parents=True)
        if write and batched:
            rundir.prepare_dir(top, any(r.resume for r in runs), runs[0].ctx)
            checkpoint.write_json_atomic(top / rundir.SEEDS_FILE, {
                "method": method, "seeds": [r.seed for r in runs],
                "runs": [r.run_dir.name for r in runs]})
        for r, template in zip(runs, templates):
            r.prepare(template)
        return [r.resume for r in runs]

    for r, resumed in zip(runs, processes.share(prepare)):
        r.resume = resumed
    states = [r.restore_newest(t) if write else t for r, t in zip(runs, templates)]
    if batched and write:
        finished = [loop.reached(mod, s, budget, generations) is not None for s in states]
        gens = [int(s.generation) for s, f in zip(states, finished) if not f]
        for i, r in enumerate(runs):
            if not finished[i] and int(states[i].generation) != min(gens):
                states[i] = r.restore_at(states[i], min(gens))
    return [processes.broadcast_state(s) for s in states]


def _program(method, args, runs, states, cfg, eval_fn, batched: bool, write: bool):
    """(the state to start from, the generation step, the loop's ``Batch``): a batch of seeds
    stacked (``poetjax.seeds``), a sharded run's traced step, or a lone run's stored programs."""
    mod = METHODS[method]
    if batched:
        from poetjax import seeds

        state = seeds.stack(states)
        step = lambda s: seeds.step(mod, s, cfg, eval_fn, args.seed_batching)  # noqa: E731
        views = lambda h: [seeds.unstack(h, i) for i in range(len(runs))]  # noqa: E731
        pick = lambda m, i: jax.tree.map(lambda x: x[i], m)  # noqa: E731
    else:
        state = states[0]
        views = lambda h: [h]  # noqa: E731
        pick = lambda m, i: m  # noqa: E731
    if not batched and (args.shard or processes.multi()):  # sharded: the step follows the layout
        step = lambda s: mod.step(s, cfg, eval_fn)  # noqa: E731
    elif not batched:  # one run, one process: stored programs (a second start loads them)
        key = method + "|" + json.dumps(runs[0].config["config"], sort_keys=True)
        step = programs.generation_step(mod, cfg, eval_fn, key)
        if write:
            print(f"[{method}] generation program: "
                  + ("loading it from the cache" if step.stored(state) else
                     "tracing and compiling it (a first start takes 30-90 s on a CPU; later "
                     "starts load it)") + f" ({compile_cache.directory()})", flush=True)
    return state, step, loop.Batch(method, mod, runs, views, pick, batched)

