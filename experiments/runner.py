"""Command-line runner shared by ``python -m experiments.{poet,rri,static}``.

Usage::

    python -m experiments.poet --preset quick --seed 1 --out runs/poet-quick-1
    python -m experiments.poet --resume runs/poet-quick-1          # continue after a crash / kill

Flags: ``--seed`` ``--budget`` (evaluations) ``--generations`` (stop after this many in total)
``--out RUN_DIR`` ``--resume RUN_DIR`` ``--preset {paper,quick,smoke}`` ``--checkpoint-every N``
``--keep K`` (checkpoints kept) ``--max-steps`` (episode horizon of the real evaluation)
``--optimizer {ga,es}`` (the agent optimiser: the paper's GA, default, or OpenAI-ES on the controller
with a fixed body as in Wang et al.'s POET; ES perturbation pairs K per preset: ``ES_PAIRS``).

Presets (see ``build_config``):

* ``paper``: the paper's values (P = 192, 4 rollouts, 1000-step episodes, 384 000 evaluations).
* ``quick``: for a CPU: P = 32, 400-step episodes, fewer POET pairs/children, thresholds scaled by
  the horizon (400/1000), a 40 000-evaluation budget (POET; 32 000 for Static/RRI).
* ``smoke``: tiny (P = 8, 100-step episodes, <= 4 pairs, creation every 4 generations, thresholds
  lowered so that environments get created and RRI hardens), ending after a few hundred to ~1 500
  evaluations: a whole run in under ~3 minutes on 2 CPU cores including compilation.

A run directory holds ``config.json`` (``poetjax.checkpoint``), ``metrics.jsonl`` (one JSON object
per generation), ``checkpoints/`` (orbax, every ``--checkpoint-every`` generations, at generation 0
and at the end), ``lineage.json`` (environment lineage, rewritten at every checkpoint) and
``final_population.npz``, plus ``morphologies.bin`` (every population's legs and fitness every
generation, ``poetjax.analysis.history``). ``--resume RUN_DIR`` restores the latest checkpoint,
truncates ``metrics.jsonl`` and ``morphologies.bin`` back to that generation and continues; the result is bit-identical to an
uninterrupted run. On resume only ``--generations``, ``--checkpoint-every`` and ``--keep`` may
change; any other flag given must match the saved config (else the run is refused, naming the
differing fields).

Reliability (README "Guarantees"): every flag and every field of a resumed config.json is validated
before any work (SystemExit naming the field, the value and the allowed range); the run directory
must be writable and have room for a checkpoint. On resume the newest checkpoint that passes every
check (fingerprint, format version, layout, SHA-256 digest) is used; newer refused ones are moved to
``quarantine/``, never deleted or overwritten; a run killed before its first checkpoint starts over.
A write failure mid-run (disk full, read-only) stops the run with a message naming the path and the
latest complete checkpoint, from which ``--resume`` continues. metrics.jsonl records ``nonfinite``:
episodes of the generation's training whose physics went non-finite (contained by ``poetjax.env``).

Hidden flags (for tests): ``--fake-eval`` replaces the physics with ``fake_eval_fn``, a cheap,
deterministic, trainable stand-in, so runner / resume tests take seconds; it is recorded in
config.json (``run.fake_eval``), so a fake run can never be resumed as a real one.
``--step-delay SECONDS`` sleeps after every generation (so a test can kill a run mid-way) and
announces every checkpoint save before it starts (``checkpoint saving: generation G``).

The real evaluation function comes from ``poetjax.evaluate.make_eval_fn(rollouts, max_steps)``,
imported lazily so that the runner (and its tests with ``--fake-eval``) does not need the physics.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from poetjax import checkpoint, curricula, es, ga, morphology, optimizers, poet, terrain
from poetjax.analysis import history as _history

PRESETS = ("paper", "quick", "smoke")
METHODS = {"poet": poet, "static": curricula.Static, "rri": curricula.RRI}
HORIZON = {"paper": 1000, "quick": 400, "smoke": 100}
CHECKPOINT_EVERY = {"paper": 10, "quick": 5, "smoke": 2}
LONG_RUN_S = 15 * 60


# --------------------------------------------------------------------------------------------------
# Fake evaluation (tests only)
# --------------------------------------------------------------------------------------------------


def fake_eval_fn(key, weights, legs, env_params):
    """A cheap deterministic stand-in for the physics (``--fake-eval``): fitness (P,) float32.

    ``200 tanh(mean of the first 16 weights) + 150 exp(-10 * mean squared relative leg error to an
    environment-dependent target) - difficulty(env) + N(0, 3^2)``, so the GA can improve it, harder
    environments score lower (the minimal criteria are meaningful), and it is pure and vmappable.
    """
    f = terrain.feature_vector(env_params)
    difficulty = 10.0 * f[0] + 20.0 * f[2] + 30.0 * f[4] + 30.0 * f[6] + 5.0 * f[7]
    low, high = jnp.asarray(morphology.LOW), jnp.asarray(morphology.HIGH)
    target = low + (high - low) * (0.5 + 0.3 * jnp.tanh(difficulty / 50.0))
    err = jnp.mean(((legs - target) / (high - low)) ** 2, axis=-1)
    skill = 200.0 * jnp.tanh(jnp.mean(weights[:, :16], axis=-1))
    noise = 3.0 * jax.random.normal(key, (weights.shape[0],))
    return (skill + 150.0 * jnp.exp(-10.0 * err) - difficulty + noise).astype(jnp.float32)


# --------------------------------------------------------------------------------------------------
# Configs
# --------------------------------------------------------------------------------------------------


ES_PAIRS = {"paper": 256, "quick": 32, "smoke": 8}  # K: 2K + 1 evaluations per ES generation


def build_config(method: str, preset: str, budget: int | None = None,
                 optimizer: str | None = None):
    """The method's config dataclass for a preset (``budget`` overrides the preset's).

    ``optimizer="es"``: the same config with ``optimizer="es"`` and ``es.antithetic_pairs =
    ES_PAIRS[preset]`` (paper: 256, i.e. Wang et al.'s 512 perturbations; quick / smoke: 2K + 1 close
    to the GA's 2P evaluations per generation), other ES values at their POET defaults.
    """
    if optimizer not in (None, "ga"):
        if optimizer not in optimizers.NAMES:
            raise ValueError(f"--optimizer = {optimizer!r} is invalid: must be one of "
                             f"{optimizers.NAMES}")
        cfg = build_config(method, preset, budget)
        return dataclasses.replace(cfg, optimizer=optimizer,
                                   es=es.ESConfig(antithetic_pairs=ES_PAIRS[preset]))
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: one of {sorted(METHODS)}")
    if preset not in PRESETS:
        raise ValueError(f"--preset = {preset!r} is invalid: must be one of {PRESETS}")
    scale = HORIZON[preset] / 1000.0
    if preset == "paper":
        gcfg = ga.GAConfig()
    elif preset == "quick":
        gcfg = ga.GAConfig(pop_size=32)
    else:
        gcfg = ga.GAConfig(pop_size=8)
    extra = {} if budget is None else {"budget": int(budget)}
    if method == "poet":
        if preset == "paper":
            kw = {}
        elif preset == "quick":
            kw = dict(max_pairs=8, num_children=8, create_every=20, repro_threshold=200.0 * scale,
                      mc_low=50.0 * scale, mc_high=300.0 * scale, archive_capacity=256,
                      budget=40_000)
        else:
            kw = dict(max_pairs=4, transfer_every=2, create_every=4, num_children=4,
                      repro_threshold=-90.0, mc_low=-200.0, mc_high=400.0, archive_capacity=64,
                      budget=1_500)
        kw.update(extra)
        return poet.POETConfig(ga=gcfg, **kw)
    if preset == "paper":
        kw = {}
    elif preset == "quick":
        kw = dict(budget=32_000)
    else:
        kw = dict(budget=16 * 15)
    if method == "rri":
        if preset == "quick":
            kw["harden_threshold"] = 150.0 * scale
        elif preset == "smoke":
            kw["harden_threshold"] = -50.0
        kw.update(extra)
        return curricula.RRIConfig(ga=gcfg, **kw)
    kw.update(extra)
    return curricula.StaticConfig(ga=gcfg, **kw)


def config_from_saved(method: str, saved: dict):
    return checkpoint.config_from_dict(METHODS[method].Config, saved["config"])


def _parser(method: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m experiments.{method}",
                                description=f"Run {method.upper()} (poetjax).")
    p.add_argument("--seed", type=int, default=None, help="PRNG seed (default 0)")
    p.add_argument("--budget", type=int, default=None,
                   help="evaluation budget (default: the preset's; paper 384000)")
    p.add_argument("--generations", type=int, default=None,
                   help="stop after this many generations in total (default: budget only)")
    p.add_argument("--out", type=str, default=None, help="run directory (default runs/<name>)")
    p.add_argument("--resume", type=str, default=None, metavar="RUN_DIR",
                   help="continue the run in RUN_DIR from its latest checkpoint")
    p.add_argument("--preset", choices=PRESETS, default=None, help="default paper")
    p.add_argument("--checkpoint-every", type=int, default=None,
                   help="checkpoint every N generations (default: paper 10, quick 5, smoke 2)")
    p.add_argument("--keep", type=int, default=None, help="checkpoints kept (default 3)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="episode horizon in steps (default: paper 1000, quick 400, smoke 100)")
    p.add_argument("--optimizer", choices=optimizers.NAMES, default=None,
                   help="agent optimiser: ga (the paper's GA on body + controller, default) or es "
                        "(OpenAI-ES on the controller, fixed default body, as Wang et al.'s POET)")
    p.add_argument("--fake-eval", action="store_const", const=True, default=None,
                   help=argparse.SUPPRESS)
    p.add_argument("--step-delay", type=float, default=0.0, help=argparse.SUPPRESS)
    return p


def _run_config(method: str, args) -> dict:
    preset = args.preset or "paper"
    cfg = build_config(method, preset, args.budget, getattr(args, "optimizer", None))
    run = {"seed": 0 if args.seed is None else int(args.seed), "preset": preset,
           "max_steps": int(args.max_steps or HORIZON[preset]), "fake_eval": bool(args.fake_eval)}
    options = {"generations": args.generations,
               "checkpoint_every": int(args.checkpoint_every or CHECKPOINT_EVERY[preset]),
               "keep": int(args.keep or 3)}
    return checkpoint.make_run_config(method, run, cfg, options)


def _agents(cfg) -> str:
    """The agent optimiser for the start line."""
    if getattr(cfg, "optimizer", "ga") == "es":
        return f"ES with K = {cfg.es.antithetic_pairs} antithetic pairs (fixed body)"
    return f"P = {cfg.ga.pop_size}"


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


SEED_MAX = 2**63 - 1
OPTION_NAMES = ("generations", "checkpoint_every", "keep")


def _invalid(field: str, value, allowed: str, where: str = "") -> SystemExit:
    return SystemExit(f"{where}{field} = {value!r} is invalid: must be {allowed}")


def _check_options(options: dict, where: str = "", style: str = "flag") -> None:
    """Check the run options (``style="flag"``: named as the CLI flags, else as config.json
    ``options.<name>``); raises SystemExit naming the field, the value and the allowed range."""
    def name(key):
        return "--" + key.replace("_", "-") if style == "flag" else f"options.{key}"

    for key, allowed, ok in (
            ("checkpoint_every", "an int >= 1", lambda v: _is_int(v) and v >= 1),
            ("keep", "an int >= 1", lambda v: _is_int(v) and v >= 1),
            ("generations", "None or an int >= 0", lambda v: v is None or (_is_int(v) and v >= 0))):
        if not ok(options.get(key)):
            raise _invalid(name(key), options.get(key), allowed, where)


def _validate_args(method: str, args) -> None:
    """Check every flag's value before anything is read or written (SystemExit naming the flag,
    the value and the allowed range). ``--preset`` and ``--optimizer`` are checked by argparse."""
    if args.seed is not None and not 0 <= args.seed <= SEED_MAX:
        raise _invalid("--seed", args.seed, f"an int in [0, {SEED_MAX}]")
    if args.budget is not None and not 1 <= args.budget <= poet.BUDGET_MAX:
        raise _invalid("--budget", args.budget, f"an int in [1, {poet.BUDGET_MAX}] (evaluations)")
    if args.max_steps is not None and args.max_steps < 1:
        raise _invalid("--max-steps", args.max_steps, "an int >= 1 (env steps per episode)")
    if not (math.isfinite(args.step_delay) and args.step_delay >= 0):
        raise _invalid("--step-delay", args.step_delay, "a finite number of seconds >= 0")
    _check_options({"generations": args.generations,
                    "checkpoint_every": 1 if args.checkpoint_every is None else args.checkpoint_every,
                    "keep": 1 if args.keep is None else args.keep})
    if args.resume is not None and args.out is not None and (
            Path(args.out).absolute() != Path(args.resume).absolute()):
        raise _invalid("--out", args.out, f"omitted with --resume (the run stays in {args.resume})")
    if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
        raise _invalid("--out", args.out, "a directory (a file of that name exists)")


def _read_saved(method: str, run_dir: Path) -> dict:
    """Read and validate ``run_dir/config.json`` for ``--resume``: the directory must exist and hold
    a run of ``method``; ``run``, ``options`` and ``config`` must have only known fields with valid
    values. Raises SystemExit naming the file, the field, the value and the allowed range."""
    if not run_dir.exists():
        raise _invalid("--resume", str(run_dir), "an existing run directory (it does not exist)")
    if not run_dir.is_dir():
        raise _invalid("--resume", str(run_dir), "a run directory (it is not a directory)")
    try:
        saved = checkpoint.read_config(run_dir)
    except checkpoint.CheckpointError as e:
        raise SystemExit(f"--resume = {str(run_dir)!r} is invalid: {e}") from None
    where = f"cannot resume {run_dir}: {run_dir / checkpoint.CONFIG_FILE}: "
    if saved["method"] not in METHODS:
        raise _invalid("method", saved["method"], f"one of {sorted(METHODS)}", where)
    if saved["method"] != method:
        raise SystemExit(str(checkpoint.ConfigMismatchError(
            run_dir, [("method", saved["method"], method)])))
    run = saved["run"]
    if not isinstance(run, dict):
        raise _invalid("run", run, "an object", where)
    known = set(_run_config(method, _parser(method).parse_args([]))["run"])
    for key in sorted(run):
        if key not in known:
            raise SystemExit(f"{where}unknown field run.{key} (known fields: {sorted(known)})")
    for key, allowed, ok in (
            ("seed", f"an int in [0, {SEED_MAX}]", lambda v: _is_int(v) and 0 <= v <= SEED_MAX),
            ("preset", f"one of {PRESETS}", lambda v: v in PRESETS),
            ("max_steps", "an int >= 1", lambda v: _is_int(v) and v >= 1),
            ("fake_eval", "a bool", lambda v: isinstance(v, bool))):
        if key not in run:
            raise SystemExit(f"{where}missing field run.{key} ({allowed})")
        if not ok(run[key]):
            raise _invalid(f"run.{key}", run[key], allowed, where)
    options = saved.get("options", {})
    if not isinstance(options, dict):
        raise _invalid("options", options, "an object", where)
    for key in sorted(options):
        if key not in OPTION_NAMES:
            raise SystemExit(f"{where}unknown field options.{key} (known fields: "
                             f"{list(OPTION_NAMES)})")
    _check_options({"checkpoint_every": 1, "keep": 1, "generations": None, **options}, where,
                   style="config")
    try:
        config_from_saved(method, saved)
    except (checkpoint.CheckpointError, ValueError, TypeError) as e:
        raise SystemExit(f"{where}config: {e}") from None
    return saved


def _committed_steps(run_dir: Path) -> list:
    """The committed checkpoint steps of a run directory (integer-named step directories)."""
    d = Path(run_dir) / checkpoint.CHECKPOINT_DIR
    if not d.is_dir():
        return []
    return sorted(int(c.name) for c in d.iterdir() if c.is_dir() and c.name.isdigit())


def _prepare_run_dir(run_dir: Path, resume: bool, ctx: dict) -> None:
    """Check (and for a new run create) the run directory before any work: it must be writable."""
    try:
        checkpoint.check_writable(run_dir)
        if (run_dir / checkpoint.CHECKPOINT_DIR).is_dir():
            checkpoint.check_writable(run_dir / checkpoint.CHECKPOINT_DIR)
    except checkpoint.CheckpointSaveError as e:
        raise SystemExit(f"cannot {'resume' if resume else 'start'} the run: {e}") from None
    ctx["run_dir"] = run_dir


def _restore(method: str, ck, template, run_dir: Path):
    """Restore the newest checkpoint that passes every check; newer refused ones are moved to
    ``run_dir/quarantine/`` (never deleted) and reported. SystemExit if none restores."""
    try:
        state, step, refused = ck.restore_newest(template)
    except checkpoint.CheckpointError as e:
        raise SystemExit(f"cannot resume {run_dir}: {e}") from None
    if refused:
        moved = ck.quarantine([s for s, _ in refused])
        for (s, why), dest in zip(refused, moved):
            print(f"[{method}] warning: checkpoint {s} refused ({why}); moved to {dest}",
                  flush=True)
        print(f"[{method}] warning: resuming from the newest good checkpoint, generation {step}",
              flush=True)
    return state


# --------------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------------


def truncate_metrics(path: Path, generation: int) -> int:
    """Keep the complete metrics.jsonl records with generation <= ``generation``; returns how many.

    Stops at the first unparsable line (a record cut by a kill). Rewritten atomically.
    """
    if not path.exists():
        return 0
    kept = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            break
        if rec.get("generation", math.inf) <= generation:
            kept.append(line)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".metrics.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write("".join(line + "\n" for line in kept))
    os.replace(tmp, path)
    return len(kept)


def _count_records(path: Path) -> int:
    """How many complete records metrics.jsonl holds (0 if it does not exist); reads only."""
    if not path.exists():
        return 0
    n = 0
    for line in path.read_text().splitlines():
        try:
            json.loads(line)
        except ValueError:
            break
        n += 1
    return n


def _save_npz_atomic(path: Path, arrays: dict) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.npz")
    os.close(fd)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _fmt_duration(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


def _fmt(x, spec=".2f") -> str:
    x = float(x)
    return format(x, spec) if math.isfinite(x) else str(x)


# --------------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------------


def main(method: str, argv=None) -> Path:
    """Parse flags, run (or resume) one run of ``method``; returns the run directory.

    Invalid flags or a damaged / mismatching run directory stop it before any work with a message
    naming the field. A failure to write the run directory mid-run (disk full, read-only, ...)
    stops it with a message naming the path; what was saved before is intact (the latest complete
    checkpoint is reported), so ``--resume`` continues once the cause is fixed.
    """
    ctx: dict = {}
    try:
        return _main(method, argv, ctx)
    except (checkpoint.CheckpointSaveError, OSError) as e:
        run_dir = ctx.get("run_dir")
        if run_dir is None:
            raise
        if ctx.get("ck") is not None:
            try:
                ctx["ck"].close()
            except Exception:  # noqa: BLE001 - best effort; the message matters
                pass
        if isinstance(e, OSError):
            what = checkpoint.describe_os_error(e) + (f" ({e.filename})" if e.filename else "")
        else:
            what = str(e)
        steps = _committed_steps(run_dir)
        raise SystemExit(
            f"[{method}] stopped: cannot write to the run directory: {what}\n"
            f"[{method}] nothing saved before is lost: the latest complete checkpoint is "
            f"{'generation ' + str(steps[-1]) if steps else 'none'} in "
            f"{run_dir / checkpoint.CHECKPOINT_DIR}; free disk space / make {run_dir} writable "
            f"and continue with --resume {run_dir}") from None


def _main(method: str, argv, ctx: dict) -> Path:
    args = _parser(method).parse_args(argv)
    _validate_args(method, args)
    mod = METHODS[method]
    resume = args.resume is not None
    if resume:
        run_dir = Path(args.resume)
        saved = _read_saved(method, run_dir)
        identity_flags = any(v is not None for v in (args.seed, args.preset, args.budget,
                                                     args.max_steps, args.fake_eval,
                                                     args.optimizer))
        if identity_flags:
            merged = argparse.Namespace(**vars(args))
            for flag, key in (("seed", "seed"), ("preset", "preset"), ("max_steps", "max_steps"),
                              ("fake_eval", "fake_eval")):
                if getattr(merged, flag) is None:
                    setattr(merged, flag, saved["run"][key])
            if args.preset is None and args.budget is None:
                merged.budget = saved["config"].get("budget")
            if args.optimizer is None:
                merged.optimizer = saved["config"].get("optimizer", "ga")
            try:
                checkpoint.check_config(run_dir, _run_config(method, merged))
            except checkpoint.ConfigMismatchError as e:
                raise SystemExit(str(e)) from None
        config = saved
        options = dict(saved.get("options", {}))
        for flag in ("generations", "checkpoint_every", "keep"):
            if getattr(args, flag) is not None:
                options[flag] = getattr(args, flag)
        options.setdefault("checkpoint_every", CHECKPOINT_EVERY[config["run"]["preset"]])
        options.setdefault("keep", 3)
        options.setdefault("generations", None)
        config = dict(config, options=options)
    else:
        config = _run_config(method, args)
        options = config["options"]
        run = config["run"]
        run_dir = Path(args.out or Path("runs") / (
            f"{method}-{run['preset']}-seed{run['seed']}-"
            f"{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}"))
        if (run_dir / checkpoint.CONFIG_FILE).exists():
            raise SystemExit(f"{run_dir} already holds a run; use --resume {run_dir} to continue "
                             f"it or choose another --out")
        if _committed_steps(run_dir):
            raise SystemExit(f"{run_dir} holds checkpoints but no {checkpoint.CONFIG_FILE}; "
                             f"refusing to mix runs: choose another --out")
    _check_options(options)
    cfg = config_from_saved(method, config)
    run = config["run"]
    budget = int(cfg.budget)
    generations = options["generations"]

    if run["fake_eval"]:
        eval_fn = fake_eval_fn
    else:
        from poetjax.evaluate import make_eval_fn  # lazy: needs the physics stack
        eval_fn = make_eval_fn(rollouts=cfg.ga.rollouts, max_steps=int(run["max_steps"]))

    _prepare_run_dir(run_dir, resume, ctx)
    metrics_path = run_dir / "metrics.jsonl"
    if resume and not _committed_steps(run_dir):
        if _count_records(metrics_path):
            raise SystemExit(f"cannot resume {run_dir}: it holds no checkpoint but its "
                             f"metrics.jsonl has records; refusing to overwrite them")
        # killed before its first checkpoint: start over (the run is a function of its config)
        print(f"[{method}] {run_dir} holds no checkpoint yet: starting it from generation 0",
              flush=True)
        resume = False
    state = mod.init(jax.random.PRNGKey(int(run["seed"])), cfg)
    need = checkpoint.state_nbytes(state) + checkpoint.FREE_SPACE_MARGIN
    free = checkpoint.free_bytes(run_dir)
    if free < need:
        raise SystemExit(f"cannot {'resume' if resume else 'start'} the run: {run_dir} has "
                         f"{free / 1e6:.1f} MB free, a checkpoint needs about {need / 1e6:.1f} MB")
    if free < (int(options["keep"]) + 1) * need:
        print(f"[{method}] warning: {run_dir} has {free / 1e6:.1f} MB free, less than "
              f"{int(options['keep']) + 1} checkpoints of {need / 1e6:.1f} MB", flush=True)
    ck = checkpoint.Checkpointer(run_dir, checkpoint.fingerprint(config),
                                 max_to_keep=int(options["keep"]), cleanup_tmp=True)
    ctx["ck"] = ck
    if resume:
        state = _restore(method, ck, state, run_dir)
        gen = int(state.generation)
        n = truncate_metrics(metrics_path, gen)
        _history.truncate(run_dir, gen)  # morphologies.bin back to the checkpoint too
        checkpoint.write_config(run_dir, config)
        print(f"[{method}] resumed {run_dir} at generation {gen} "
              f"({int(mod.evaluations(state))} evaluations; {n} metrics records kept)", flush=True)
    else:
        checkpoint.write_config(run_dir, config)
        metrics_path.write_text("")
        _history.HistoryWriter(run_dir, fresh=True).append(state)  # generation 0 bodies
        ck.save(0, state)  # last: a run killed before it has no checkpoint and starts over
        print(f"[{method}] new run in {run_dir}: preset {run['preset']}, seed {run['seed']}, "
              f"budget {budget} evaluations, {_agents(cfg)}, horizon {run['max_steps']}"
              f"{' (FAKE evaluation)' if run['fake_eval'] else ''}; backend "
              f"{jax.default_backend()}", flush=True)
        if method == "poet" and cfg.archive_capacity < cfg.archive_bound():
            print(f"[{method}] warning: archive_capacity {cfg.archive_capacity} < "
                  f"{cfg.archive_bound()} rows the budget could need; admissions stop when it is "
                  f"full", flush=True)

    gen = int(state.generation)
    steps_here, t_first_done, evals_first_done = 0, None, None
    estimated = False
    reason = "budget"
    try:
        with open(metrics_path, "a") as mf:
            while True:
                evals = int(mod.evaluations(state))
                if evals >= budget:
                    reason = "budget"
                    break
                if generations is not None and gen >= generations:
                    reason = "generations"
                    break
                t0 = time.perf_counter()
                new_state, metrics = mod.step(state, cfg, eval_fn)
                metrics = jax.device_get(metrics)
                dt = time.perf_counter() - t0
                state = new_state
                gen = int(metrics["generation"])
                rec = mod.to_json(state, metrics)
                if "nonfinite" in metrics:  # episodes whose physics went non-finite (contained)
                    rec["nonfinite"] = int(metrics["nonfinite"])
                rec["step_seconds"] = round(dt, 4)
                mf.write(json.dumps(rec, allow_nan=False) + "\n")
                mf.flush()
                _history.HistoryWriter(run_dir).append(state)  # morphologies.bin (analysis)
                steps_here += 1
                now = time.perf_counter()
                evals = int(metrics["evaluations"])
                if steps_here == 1:
                    t_first_done, evals_first_done = now, evals
                    eta = math.nan
                else:
                    rate = (evals - evals_first_done) / max(now - t_first_done, 1e-9)
                    left_e = max(budget - evals, 0) / max(rate, 1e-9)
                    gen_rate = (steps_here - 1) / max(now - t_first_done, 1e-9)
                    left_g = (math.inf if generations is None
                              else max(generations - gen, 0) / max(gen_rate, 1e-9))
                    eta = min(left_e, left_g)
                    if not estimated:
                        estimated = True
                        print(f"[{method}] estimated duration: ~{_fmt_duration(eta)} more "
                              f"({rate:.0f} evaluations/s after compilation, backend "
                              f"{jax.default_backend()})", flush=True)
                        if eta > LONG_RUN_S and jax.default_backend() == "cpu":
                            print(f"[{method}] this is a long run on a CPU; for a quick look use "
                                  f"--preset quick (or --preset smoke)", flush=True)
                extra = mod.progress(metrics)
                if rec.get("nonfinite"):
                    extra = f"{extra + ' | ' if extra else ''}non-finite episodes {rec['nonfinite']}"
                print(f"[{method}] gen {gen:5d} | evals {evals}/{budget} "
                      f"({100.0 * evals / budget:5.1f}%) | pairs {int(metrics['active_pairs'])} "
                      f"| best {_fmt(metrics['best_fitness'])} | ANNECS "
                      f"{int(metrics.get('annecs', 0))}{' | ' + extra if extra else ''} "
                      f"| {dt:.2f} s | ETA {_fmt_duration(eta)}", flush=True)
                if gen % int(options["checkpoint_every"]) == 0:
                    if args.step_delay > 0:  # test mode: lets a test kill the run during a save
                        print(f"[{method}] checkpoint saving: generation {gen}", flush=True)
                    ck.save(gen, state)
                    checkpoint.write_json_atomic(run_dir / "lineage.json", mod.lineage(state))
                    print(f"[{method}] checkpoint saved: generation {gen}", flush=True)
                if args.step_delay > 0:
                    time.sleep(args.step_delay)
    except KeyboardInterrupt:
        ck.save(int(state.generation), state)
        print(f"\n[{method}] interrupted: checkpoint saved at generation {int(state.generation)}; "
              f"resume with --resume {run_dir}", flush=True)
        ck.close()
        raise SystemExit(130)

    ck.save(gen, state)
    ck.close()
    checkpoint.write_json_atomic(run_dir / "lineage.json", mod.lineage(state))
    _save_npz_atomic(run_dir / "final_population.npz", mod.final_arrays(state))
    print(f"[{method}] done ({reason}): generation {gen}, {int(mod.evaluations(state))} "
          f"evaluations; results in {run_dir}", flush=True)
    return run_dir


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1] if len(sys.argv) > 1 else "poet", sys.argv[2:])
