"""Command-line runner shared by ``python -m experiments.{poet,rri,static}``.

Usage::

    python -m experiments.poet --preset quick --seed 1 --out runs/poet-quick-1
    python -m experiments.poet --resume runs/poet-quick-1          # continue after a crash / kill

Flags: ``--seed`` ``--budget`` (an optional cap on the total evaluations) ``--generations`` (stop
after this many in total; default: the preset's, ``GENERATIONS``; may be raised on ``--resume`` to
extend a run)
``--out RUN_DIR`` ``--resume RUN_DIR`` ``--preset {paper,quick,smoke}`` ``--checkpoint-every N``
``--keep K`` (checkpoints kept) ``--max-steps`` (episode horizon of the real evaluation, at most
``MAX_STEPS_MAX``) ``--set FIELD=VALUE`` (repeatable) and ``--config FILE.json`` (any config
field or run option by its config.json name: ``experiments.overrides``) ``--render-every G`` (a
clip of the best walkers every G generations in ``RUN_DIR/clips/``: ``poetjax.clips``)
``--optimizer {ga,es}`` (the agent optimiser: the paper's GA, default, or OpenAI-ES on the controller
with a fixed body as in Wang et al.'s POET; ES perturbation pairs K per preset: ``ES_PAIRS``).

Scale-out flags (README "Scaling out"): ``--seeds LIST`` (e.g. ``0-9``: S seeds in one program,
one run directory ``OUT/seed<s>`` each plus ``OUT/seeds.json``; ``--resume OUT`` continues the
batch; ``--seed-batching {map,vmap}``), ``--shard`` (individuals over every device),
``--coordinator HOST:PORT --num-processes N --process-id I`` or ``--distributed`` (SLURM / Open MPI
autodetection) for ``jax.distributed``: process 0 alone reads and writes the run directory.

Presets (see ``build_config``). Every method of a preset runs the same number of generations
(``GENERATIONS``), so a study compares populations of equal age; no preset caps the total
evaluations (``--budget`` adds such a cap; a run stops at whichever limit comes first, and
config.json's ``run.limit`` says which govern: ``"generations"`` or ``"generations or budget"``).
Every evaluation is still counted and logged by kind (training / transfer / minimal criterion):

* ``paper``: the paper's values (P = 192, 4 rollouts, 1000-step episodes, 1000 generations: a
  Static run's 384 000 evaluations, and POET's root pair trains as long with up to 20 pairs).
* ``quick``: for a CPU: P = 32, 400-step episodes, fewer POET pairs/children, thresholds scaled by
  the horizon (400/1000), 50 generations (a quick POET run is about an hour on a 2-core CPU;
  README "Run time" says how that was estimated).
* ``smoke``: tiny (P = 8, 100-step episodes, <= 4 pairs, creation every 4 generations, thresholds
  lowered so that environments get created and RRI hardens), 16 generations: a whole run in under
  ~3 minutes on 2 CPU cores including compilation.

Methods are independent: a run's key is ``method_key(method, seed)`` = ``fold_in(PRNGKey(seed),
METHOD_IDS[method])``, so no two methods of one seed share random draws (initial population
included; docs/design.md "Independent methods").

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
latest complete checkpoint, from which ``--resume`` continues. SIGINT and SIGTERM (a cluster's
preemption) save a checkpoint of the last complete generation and exit with 128 + the signal number;
run files get the permissions of a plain ``open`` under the user's umask. metrics.jsonl records
``nonfinite``: episodes of the generation's training whose physics went non-finite (contained by
``poetjax.env``).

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
import signal
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import overrides, quiet
from poetjax import (checkpoint, compile_cache, curricula, devices, es, ga, morphology, optimizers,
                     poet, programs, terrain)
from poetjax.analysis import history as _history

PRESETS = ("paper", "quick", "smoke")
METHODS = {"poet": poet, "static": curricula.Static, "rri": curricula.RRI}
METHOD_IDS = {"static": 0, "rri": 1, "poet": 2}  # fold_in data of each method's key
GENERATIONS = {"paper": 1000, "quick": 50, "smoke": 16}  # the run length of every method
LIMITS = ("generations", "generations or budget")  # config.json run.limit
HORIZON = {"paper": 1000, "quick": 400, "smoke": 100}
CHECKPOINT_EVERY = {"paper": 10, "quick": 5, "smoke": 2}
LONG_RUN_S = 15 * 60
# The longest episode horizon accepted (--max-steps): 10x the paper's 1000 steps, 200 s of simulated
# time at 50 FPS, in which even a walker at 0.45 m/s reaches the flag (88.7 m); beyond it an episode
# only adds standing still, while every evaluation of the run costs max_steps physics steps.
MAX_STEPS_MAX = 10_000


# --------------------------------------------------------------------------------------------------
# Fake evaluation (tests only)
# --------------------------------------------------------------------------------------------------


def method_key(method: str, seed: int) -> jax.Array:
    """The root key of a run of ``method``: ``fold_in(PRNGKey(seed), METHOD_IDS[method])``, so two
    methods of one seed draw independent streams (partitionable threefry would otherwise make
    ``split(k, 2)[:2] == split(k, 4)[:2]``, pairing Static's and RRI's draws)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), METHOD_IDS[method])


def run_limit(budget) -> str:
    """config.json ``run.limit``: which limits end a run (the preset's generations always do)."""
    return LIMITS[0] if budget is None else LIMITS[1]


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
    """The method's config dataclass for a preset; ``budget``: an optional evaluation cap (no
    preset has one: runs are as long as ``GENERATIONS[preset]``).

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
                      mc_low=50.0 * scale, mc_high=300.0 * scale, archive_capacity=256)
        else:
            kw = dict(max_pairs=4, transfer_every=2, create_every=4, num_children=4,
                      repro_threshold=-90.0, mc_low=-200.0, mc_high=400.0, archive_capacity=64)
        kw.update(extra)
        return poet.POETConfig(ga=gcfg, **kw)
    kw = {}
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
                   help="optional cap on the total evaluations (default: none; the run stops at "
                        "whichever of --generations / --budget comes first)")
    p.add_argument("--generations", type=int, default=None,
                   help="stop after this many generations in total (default: the preset's, paper "
                        f"{GENERATIONS['paper']}, quick {GENERATIONS['quick']}, smoke "
                        f"{GENERATIONS['smoke']}; may be raised on --resume)")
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
    p.add_argument("--seeds", type=str, default=None, metavar="LIST",
                   help="run several seeds in one program (e.g. 0-9 or 0,3,5): one run directory "
                        "per seed under --out, each identical to that seed run alone")
    p.add_argument("--seed-batching", choices=("map", "vmap"), default="map",
                   help="how --seeds share the program: map (default; each seed bit-identical to "
                        "it run alone) or vmap (vectorised over seeds: faster on accelerators, "
                        "equal to a lone run only to float32 round-off with the real physics)")
    p.add_argument("--devices", type=int, default=None, metavar="N",
                   help="devices every evaluation's walkers are split over (default: on a CPU one "
                        "host device per core, elsewhere every device; a resume uses the run's "
                        "recorded count)")
    p.add_argument("--allow-device-change", action="store_true",
                   help="resume on another --devices count than the run was made with (the "
                        "continued run then differs from an uninterrupted one by float32 round-off)")
    p.add_argument("--shard", action="store_true",
                   help="split every population's individuals over all devices (the same search; "
                        "with the real physics equal to one device up to float32 round-off); "
                        "always on with several processes")
    p.add_argument("--coordinator", type=str, default=None, metavar="HOST:PORT",
                   help="jax.distributed coordinator (process 0's address); with --num-processes "
                        "and --process-id")
    p.add_argument("--num-processes", type=int, default=None, help="processes in the run")
    p.add_argument("--process-id", type=int, default=None, help="this process's index")
    p.add_argument("--distributed", action="store_true",
                   help="join a jax.distributed run autodetected from SLURM / Open MPI")
    p.add_argument("--set", action="append", default=None, metavar="FIELD=VALUE",
                   help="set any config field by its config.json name (e.g. ga.pop_size=64, "
                        "mc_high=250, es.sigma=0.05) or run option (max_steps=80, generations=5); "
                        "repeatable; checked by the config's validators")
    p.add_argument("--config", dest="config_file", default=None, metavar="FILE.json",
                   help="settings from a JSON file (a run's config.json, or {field: value}), "
                        "applied on top of the preset and below the flags and --set")
    p.add_argument("--render-every", type=int, default=None, metavar="G",
                   help="every G generations write a clip of the best walker of each population "
                        "to RUN_DIR/clips/ (default: off; needs the real physics)")
    p.add_argument("--fake-eval", action="store_const", const=True, default=None,
                   help=argparse.SUPPRESS)
    p.add_argument("--step-delay", type=float, default=0.0, help=argparse.SUPPRESS)
    return p


def _apply_settings(method: str, args) -> None:
    """Fold ``--config`` and ``--set`` into ``args`` (``experiments.overrides``)."""
    overrides.apply_to_args(method, args, METHODS[method].Config)


def _settings_config(cfg, args):
    """``cfg`` with the ``--set`` / ``--config`` config fields applied and checked."""
    return overrides.apply_to_config(cfg, getattr(args, "config_overrides", None) or {},
                                     getattr(args, "override_sources", None) or {})


def _check_budget(cfg, args) -> None:
    """A budget below one generation's evaluations would end the run before it starts."""
    opt, ocfg = optimizers.of(cfg)
    per_gen = int(opt.evaluations_per_generation(ocfg))
    if cfg.budget is not None and int(cfg.budget) < per_gen:
        what = (f"2 x ga.pop_size = {per_gen}" if opt.name == "ga"
                else f"2 x es.antithetic_pairs + 1 = {per_gen}")
        src = (getattr(args, "override_sources", None) or {}).get("budget")
        raise _invalid("--budget", int(cfg.budget), f"an int >= {per_gen}, the evaluations of one "
                       f"generation ({what})", "" if src is None else f"{src}: ")


def _run_config(method: str, args, base_cfg=None) -> dict:
    """The config.json dict of a run from its flags (``base_cfg``: the config to apply ``--set`` /
    ``--config`` to instead of the preset's, e.g. a resumed run's saved one)."""
    preset = args.preset or "paper"
    cfg = (build_config(method, preset, args.budget, getattr(args, "optimizer", None))
           if base_cfg is None else base_cfg)
    cfg = _settings_config(cfg, args)
    _check_budget(cfg, args)
    run = {"seed": 0 if args.seed is None else int(args.seed), "preset": preset,
           "max_steps": int(args.max_steps or HORIZON[preset]), "fake_eval": bool(args.fake_eval),
           "limit": run_limit(cfg.budget)}
    options = {"generations": int(GENERATIONS[preset] if args.generations is None
                                  else args.generations),
               "checkpoint_every": int(args.checkpoint_every or CHECKPOINT_EVERY[preset]),
               "keep": int(args.keep or 3), "devices": int(getattr(args, "devices", None) or 1)}
    return checkpoint.make_run_config(method, run, cfg, options)


def _agents(cfg) -> str:
    """The agent optimiser for the start line."""
    if getattr(cfg, "optimizer", "ga") == "es":
        return f"ES with K = {cfg.es.antithetic_pairs} antithetic pairs (fixed body)"
    return f"P = {cfg.ga.pop_size}"


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


SEED_MAX = 2**63 - 1
OPTION_NAMES = ("generations", "checkpoint_every", "keep", "devices")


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
            ("devices", "an int >= 1", lambda v: _is_int(v) and v >= 1),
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
    if args.max_steps is not None and not 1 <= args.max_steps <= MAX_STEPS_MAX:
        raise _invalid("--max-steps", args.max_steps,
                       f"an int in [1, {MAX_STEPS_MAX}] (env steps per episode)")
    if args.render_every is not None and args.render_every < 1:
        raise _invalid("--render-every", args.render_every, "an int >= 1 (generations)")
    if not (math.isfinite(args.step_delay) and args.step_delay >= 0):
        raise _invalid("--step-delay", args.step_delay, "a finite number of seconds >= 0")
    _check_options({"generations": args.generations,
                    "checkpoint_every": 1 if args.checkpoint_every is None else args.checkpoint_every,
                    "keep": 1 if args.keep is None else args.keep,
                    "devices": 1 if args.devices is None else args.devices})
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
            ("max_steps", f"an int in [1, {MAX_STEPS_MAX}]",
             lambda v: _is_int(v) and 1 <= v <= MAX_STEPS_MAX),
            ("fake_eval", "a bool", lambda v: isinstance(v, bool)),
            ("limit", f"one of {LIMITS}", lambda v: v in LIMITS)):
        if key not in run:
            old = ("; a run directory written before runs were limited by generations (and the "
                   "methods' keys made independent) cannot be resumed by this version"
                   if key == "limit" else "")
            raise SystemExit(f"{where}missing field run.{key} ({allowed}){old}")
        if not ok(run[key]):
            raise _invalid(f"run.{key}", run[key], allowed, where)
    options = saved.get("options", {})
    if not isinstance(options, dict):
        raise _invalid("options", options, "an object", where)
    for key in sorted(options):
        if key not in OPTION_NAMES:
            raise SystemExit(f"{where}unknown field options.{key} (known fields: "
                             f"{list(OPTION_NAMES)})")
    _check_options({"checkpoint_every": 1, "keep": 1, "generations": None, "devices": 1,
                    **options}, where,
                   style="config")
    try:
        cfg = config_from_saved(method, saved)
    except (checkpoint.CheckpointError, ValueError, TypeError) as e:
        raise SystemExit(f"{where}config: {e}") from None
    if run["limit"] != run_limit(cfg.budget):
        raise _invalid("run.limit", run["limit"], f"{run_limit(cfg.budget)!r} (config.budget is "
                       f"{cfg.budget})", where)
    if cfg.budget is None and options.get("generations") is None:
        raise _invalid("options.generations", None, "an int >= 0 (config.budget is None: the "
                       "generations are the run's only limit)", where)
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
    os.fchmod(fd, checkpoint.file_mode())  # as a plain open would (mkstemp: 0o600)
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
    os.fchmod(fd, checkpoint.file_mode())  # as a plain open would (mkstemp: 0o600)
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
# Seeds, devices and processes
# --------------------------------------------------------------------------------------------------

SEEDS_FILE = "seeds.json"  # marks a batched-seeds directory: {"method", "seeds", "runs"}


def parse_seeds(text: str) -> list:
    """``--seeds``: ``"0,1,2"``, ``"0-9"`` (inclusive) or a mix (``"0-2,7"``) -> sorted unique ints.

    Raises SystemExit naming the flag, the value and the allowed form.
    """
    allowed = (f"a comma-separated list of seeds or inclusive ranges (e.g. 0-9 or 0,3,5-7), each in "
               f"[0, {SEED_MAX}], at least one")
    out = []
    try:
        for part in str(text).split(","):
            part = part.strip()
            if "-" in part[1:]:
                a, b = part.split("-", 1)
                a, b = int(a), int(b)
                if b < a:
                    raise ValueError
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise _invalid("--seeds", text, allowed) from None
    if not out or any(not 0 <= s <= SEED_MAX for s in out):
        raise _invalid("--seeds", text, allowed)
    if len(set(out)) != len(out):
        raise _invalid("--seeds", text, allowed + ", no seed twice")
    return sorted(out)


def _join_processes(args) -> None:
    """``jax.distributed.initialize`` when any of ``--coordinator/--num-processes/--process-id/
    --distributed`` is given (``--distributed`` alone: SLURM / Open MPI autodetection)."""
    explicit = (args.coordinator, args.num_processes, args.process_id)
    if not args.distributed and all(v is None for v in explicit):
        return
    if args.num_processes is not None and args.num_processes < 1:
        raise _invalid("--num-processes", args.num_processes, "an int >= 1")
    if args.process_id is not None and args.num_processes is not None and not (
            0 <= args.process_id < args.num_processes):
        raise _invalid("--process-id", args.process_id,
                       f"an int in [0, {args.num_processes - 1}] (--num-processes - 1)")
    if any(v is not None for v in explicit) and any(v is None for v in explicit):
        missing = [f for f, v in zip(("--coordinator", "--num-processes", "--process-id"), explicit)
                   if v is None]
        raise SystemExit(f"{', '.join(missing)} missing: give --coordinator HOST:PORT, "
                         f"--num-processes N and --process-id I together, or --distributed alone "
                         f"to autodetect them (SLURM / Open MPI)")
    from poetjax import distributed

    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except (RuntimeError, ValueError) as e:
        raise SystemExit(f"cannot join the distributed run: {e}") from None


def _recorded_devices(args) -> int | None:
    """The device count the ``--resume`` run was made with (options.devices of its config.json, of
    a batch's first run; 1 when not recorded), or None for a new run or an unreadable directory
    (``_plan`` then reports what is wrong). Plain JSON: jax must not start before the devices are
    configured."""
    if args.resume is None:
        return None
    top = Path(args.resume)
    try:
        if (top / SEEDS_FILE).is_file():
            top = top / json.loads((top / SEEDS_FILE).read_text())["runs"][0]
        saved = json.loads((top / checkpoint.CONFIG_FILE).read_text())
        n = saved.get("options", {}).get("devices", 1)
    except (OSError, ValueError, KeyError, IndexError, TypeError, AttributeError):
        return None
    return n if _is_int(n) and n >= 1 else None


def _configure_devices(args) -> int | None:
    """Before jax starts: one host device per core unless told otherwise (``--devices``, the
    resumed run's recorded count, ``$POETJAX_DEVICES`` or the user's XLA_FLAGS). A resume under
    another count than recorded is refused unless ``--allow-device-change``. Returns the count
    asked for (None: every device)."""
    recorded = _recorded_devices(args)
    if (recorded is not None and args.devices is not None and args.devices != recorded
            and not args.allow_device_change):
        raise SystemExit(
            f"--devices = {args.devices} differs from the {recorded} device(s) {args.resume} was "
            f"run with: a run is a pure function of its config, seed and device count (the split "
            f"evaluation's float32 round-off depends on it); resume with --devices {recorded}, or "
            f"pass --allow-device-change to continue on {args.devices} device(s) anyway")
    want = args.devices if args.devices is not None else recorded
    devices.use_all_cores(want)
    return want


def _devices_in_force(want: int | None) -> int:
    """Devices the evaluations are split over, once jax has started: every device of the run with
    several processes, else ``want`` (checked against what this process sees) or every device."""
    have = jax.device_count()
    if _multi() or want is None:
        return have
    if want > have:
        raise SystemExit(f"--devices = {want} is invalid: this process sees {have} "
                         f"{jax.default_backend()} device(s) (on a CPU, XLA_FLAGS="
                         f"{os.environ.get('XLA_FLAGS', '')!r} fixes the host device count)")
    return want


def _multi() -> bool:
    return jax.process_count() > 1


def _share(payload_fn):
    """Run ``payload_fn`` (returning a JSON-friendly object) on process 0 and give its result, or
    its SystemExit, to every process. Single-process: just calls it."""
    if not _multi():
        return payload_fn()
    from jax.experimental import multihost_utils as mu

    if jax.process_index() == 0:
        try:
            msg = {"ok": payload_fn()}
        except SystemExit as e:
            msg = {"exit": str(e.code)}
        data = np.frombuffer(json.dumps(msg).encode(), np.uint8)
    else:
        data = np.zeros(0, np.uint8)
    n = int(mu.broadcast_one_to_all(np.asarray([data.size], np.int32))[0])
    buf = np.zeros(n, np.uint8)
    buf[:data.size] = data
    msg = json.loads(bytes(np.asarray(mu.broadcast_one_to_all(buf), np.uint8)).decode())
    if "exit" in msg:
        raise SystemExit(msg["exit"] if jax.process_index() == 0
                         else f"process 0 stopped the run: {msg['exit']}")
    return msg["ok"]


def _place(state, args, cfg, batched: bool):
    """Lay ``state`` (host values, identical on every process) out for the step: individuals over
    every device (``--shard``, and always with several processes), else as it is."""
    if not (args.shard or _multi()):
        return state
    from poetjax import distributed, sharding

    try:
        shardings = sharding.state_shardings(state, sharding.make_mesh(), cfg.ga.pop_size,
                                             batched=batched)
    except ValueError as e:
        raise SystemExit(f"--shard: {e}") from None
    return distributed.place(state, shardings)


def _to_host(tree):
    """``tree`` with every leaf readable here (numpy): a collective gather with several processes."""
    if not _multi():
        return tree
    from poetjax import distributed

    return distributed.gather(tree)


def _broadcast_state(state):
    """Process 0's state (restored or initial) on every process (host numpy)."""
    if not _multi():
        return state
    from jax.experimental import multihost_utils as mu

    return jax.tree.map(np.asarray, mu.broadcast_one_to_all(state))


# --------------------------------------------------------------------------------------------------
# One run directory
# --------------------------------------------------------------------------------------------------


class _RunDir:
    """The files of one run (one seed): config.json, checkpoints, metrics.jsonl, morphologies.bin,
    lineage.json, final_population.npz. Only process 0 writes (``write=False`` elsewhere)."""

    def __init__(self, method: str, run_dir: Path, config: dict, resume: bool, args, ctx: dict,
                 write: bool = True):
        self.method, self.mod = method, METHODS[method]
        self.run_dir, self.config, self.resume, self.args = Path(run_dir), config, resume, args
        self.options = config["options"]
        self.cfg = config_from_saved(method, config)
        self.write, self.ctx = write, ctx
        self.metrics_path = self.run_dir / "metrics.jsonl"
        self.ck, self.mf, self.done = None, None, False

    @property
    def seed(self) -> int:
        return int(self.config["run"]["seed"])

    def prepare(self, template) -> None:
        """Check the directory (writable, room for checkpoints) and open the checkpointer; a resume
        of a run killed before its first checkpoint becomes a fresh start."""
        if not self.write:
            return
        _prepare_run_dir(self.run_dir, self.resume, self.ctx)
        if self.resume and not _committed_steps(self.run_dir):
            if _count_records(self.metrics_path):
                raise SystemExit(f"cannot resume {self.run_dir}: it holds no checkpoint but its "
                                 f"metrics.jsonl has records; refusing to overwrite them")
            print(f"[{self.method}] {self.run_dir} holds no checkpoint yet: starting it from "
                  f"generation 0", flush=True)
            self.resume = False
        need = checkpoint.state_nbytes(template) + checkpoint.FREE_SPACE_MARGIN
        free = checkpoint.free_bytes(self.run_dir)
        what = "resume" if self.resume else "start"
        if free < need:
            raise SystemExit(f"cannot {what} the run: {self.run_dir} has {free / 1e6:.1f} MB free, "
                             f"a checkpoint needs about {need / 1e6:.1f} MB")
        keep = int(self.options["keep"])
        if free < (keep + 1) * need:
            print(f"[{self.method}] warning: {self.run_dir} has {free / 1e6:.1f} MB free, less "
                  f"than {keep + 1} checkpoints of {need / 1e6:.1f} MB", flush=True)
        self.ck = checkpoint.Checkpointer(self.run_dir, checkpoint.fingerprint(self.config),
                                          max_to_keep=keep, cleanup_tmp=True)
        self.ctx.setdefault("cks", []).append(self.ck)

    def restore_newest(self, template):
        """The newest checkpoint that passes every check (refused newer ones are quarantined), or
        ``template`` for a fresh start."""
        if not self.resume:
            return template
        return _restore(self.method, self.ck, template, self.run_dir)

    def restore_at(self, template, generation: int):
        """The checkpoint of ``generation`` (a batched resume goes back to the seeds' common one)."""
        try:
            return self.ck.restore(template, generation)
        except checkpoint.CheckpointError as e:
            raise SystemExit(f"cannot resume {self.run_dir} at generation {generation}, the newest "
                             f"generation every seed of the batch has: {e}") from None

    def start(self, state) -> None:
        """Write the start of the run (fresh: config, empty metrics, generation-0 bodies and
        checkpoint; resume: files truncated back to the restored generation)."""
        if not self.write:
            return
        gen = int(state.generation)
        if self.resume:
            n = truncate_metrics(self.metrics_path, gen)
            _history.truncate(self.run_dir, gen)  # morphologies.bin back to the checkpoint too
            checkpoint.write_config(self.run_dir, self.config)
            print(f"[{self.method}] resumed {self.run_dir} at generation {gen} "
                  f"({int(self.mod.evaluations(state))} evaluations; {n} metrics records kept)",
                  flush=True)
        else:
            checkpoint.write_config(self.run_dir, self.config)
            self.metrics_path.write_text("")
            _history.HistoryWriter(self.run_dir, fresh=True).append(state)  # generation 0 bodies
            self.ck.save(0, state)  # last: a run killed before it has no checkpoint, starts over
        self.mf = open(self.metrics_path, "a")

    def record(self, state, metrics, dt: float) -> dict:
        """Append the generation's metrics record and bodies; returns the record."""
        rec = self.mod.to_json(state, metrics)
        if "nonfinite" in metrics:  # episodes whose physics went non-finite (contained)
            rec["nonfinite"] = int(metrics["nonfinite"])
        rec["step_seconds"] = round(dt, 4)
        if self.write:
            self.mf.write(json.dumps(rec, allow_nan=False) + "\n")
            self.mf.flush()
            _history.HistoryWriter(self.run_dir).append(state)  # morphologies.bin (analysis)
        return rec

    def save(self, state, announce: bool = False) -> None:
        """Checkpoint ``state`` and rewrite lineage.json."""
        if not self.write:
            return
        gen = int(state.generation)
        if announce:  # test mode: lets a test kill the run during a save
            print(f"[{self.method}] checkpoint saving: generation {gen}", flush=True)
        self.ck.save(gen, state)
        checkpoint.write_json_atomic(self.run_dir / "lineage.json", self.mod.lineage(state))
        print(f"[{self.method}] checkpoint saved: generation {gen}"
              f"{'' if self.args.seeds is None else f' (seed {self.seed})'}", flush=True)

    def finish(self, state, reason: str) -> None:
        """Final checkpoint, lineage and final_population.npz."""
        self.done = True
        if not self.write:
            return
        gen = int(state.generation)
        self.ck.save(gen, state)
        checkpoint.write_json_atomic(self.run_dir / "lineage.json", self.mod.lineage(state))
        _save_npz_atomic(self.run_dir / "final_population.npz", self.mod.final_arrays(state))
        self.close()
        print(f"[{self.method}] done ({reason}): generation {gen}, "
              f"{int(self.mod.evaluations(state))} evaluations; results in {self.run_dir}",
              flush=True)

    def close(self) -> None:
        if self.mf is not None:
            self.mf.close()
            self.mf = None
        if self.ck is not None:
            self.ck.close()
            self.ck = None


# --------------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------------


def main(method: str, argv=None) -> Path:
    """Parse flags, run (or resume) one run of ``method`` (or a batch of seeds); returns the run
    directory (for ``--seeds``, the directory holding one run directory per seed).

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
        for ck in ctx.get("cks", []):
            try:
                ck.close()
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


def _resume_config(method: str, args, run_dir: Path) -> dict:
    """The saved config of ``run_dir`` with the changeable options of ``args`` applied; identity
    flags given must match it (SystemExit naming the differing fields)."""
    saved = _read_saved(method, run_dir)
    identity_flags = any(v is not None for v in (args.seed, args.preset, args.budget,
                                                 args.max_steps, args.fake_eval, args.optimizer))
    if identity_flags or getattr(args, "config_overrides", None):
        merged = argparse.Namespace(**vars(args))
        merged.seed = saved["run"]["seed"] if args.seed is None else args.seed
        for flag in ("preset", "max_steps", "fake_eval"):
            if getattr(merged, flag) is None:
                setattr(merged, flag, saved["run"][flag])
        if args.preset is None and args.budget is None:
            merged.budget = saved["config"].get("budget")
        if args.optimizer is None:
            merged.optimizer = saved["config"].get("optimizer", "ga")
        base = None
        if args.preset is None:  # the saved config (which may hold --set values) is the base
            base = config_from_saved(method, saved)
            changes = {k: v for k, v in (("budget", args.budget), ("optimizer", args.optimizer))
                       if v is not None}
            try:
                base = dataclasses.replace(base, **changes)
            except ValueError as e:
                raise SystemExit(str(e)) from None
        try:
            checkpoint.check_config(run_dir, _run_config(method, merged, base))
        except checkpoint.ConfigMismatchError as e:
            raise SystemExit(str(e)) from None
    options = dict(saved.get("options", {}))
    for flag in OPTION_NAMES:
        if getattr(args, flag) is not None:
            options[flag] = getattr(args, flag)
    options.setdefault("checkpoint_every", CHECKPOINT_EVERY[saved["run"]["preset"]])
    options.setdefault("keep", 3)
    options.setdefault("generations", None)
    options.setdefault("devices", 1)  # config.json written before the device count was recorded
    _check_options(options)
    return dict(saved, options=options)


def _new_run_dir(run_dir: Path) -> None:
    if (run_dir / checkpoint.CONFIG_FILE).exists() or (run_dir / SEEDS_FILE).exists():
        raise SystemExit(f"{run_dir} already holds a run; use --resume {run_dir} to continue it or "
                         f"choose another --out")
    if _committed_steps(run_dir):
        raise SystemExit(f"{run_dir} holds checkpoints but no {checkpoint.CONFIG_FILE}; refusing "
                         f"to mix runs: choose another --out")


def _plan(method: str, args) -> dict:
    """Every run of this invocation, decided (on process 0) before any work: ``{"top": dir,
    "batched": bool, "runs": [{"dir", "config", "resume"}, ...]}``."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    if args.resume is not None:
        top = Path(args.resume)
        seeds_file = top / SEEDS_FILE
        if seeds_file.is_file():
            try:
                batch = json.loads(seeds_file.read_text())
                names, listed = list(batch["runs"]), [int(s) for s in batch["seeds"]]
                if batch["method"] != method or len(names) != len(listed):
                    raise ValueError(f"method {batch['method']!r}, {len(names)} runs for "
                                     f"{len(listed)} seeds")
            except (ValueError, KeyError, TypeError) as e:
                raise SystemExit(f"cannot resume {top}: {seeds_file} is damaged or not a "
                                 f"{method} batch ({e})") from None
            if args.seeds is not None and parse_seeds(args.seeds) != listed:
                raise SystemExit(f"--seeds = {args.seeds!r} does not match the batch in {top} "
                                 f"(seeds {listed})")
            runs = [{"dir": str(top / n), "config": _resume_config(method, args, top / n),
                     "resume": True} for n in names]
            return {"top": str(top), "batched": True, "runs": runs}
        if args.seeds is not None:
            raise _invalid("--seeds", args.seeds, f"omitted when resuming a single run ({top} "
                           f"holds no {SEEDS_FILE})")
        return {"top": str(top), "batched": False,
                "runs": [{"dir": str(top), "config": _resume_config(method, args, top),
                          "resume": True}]}
    if args.seeds is None:
        config = _run_config(method, args)
        run = config["run"]
        top = Path(args.out or Path("runs") / f"{method}-{run['preset']}-seed{run['seed']}-{stamp}")
        _new_run_dir(top)
        return {"top": str(top), "batched": False,
                "runs": [{"dir": str(top), "config": config, "resume": False}]}
    if args.seed is not None:
        raise _invalid("--seed", args.seed, "omitted with --seeds (the batch's seeds)")
    listed = parse_seeds(args.seeds)
    preset = args.preset or "paper"
    top = Path(args.out or Path("runs") / f"{method}-{preset}-seeds{listed[0]}-{listed[-1]}-{stamp}")
    _new_run_dir(top)
    runs = []
    for s in listed:
        config = _run_config(method, argparse.Namespace(**dict(vars(args), seed=s)))
        _new_run_dir(top / f"seed{s}")
        runs.append({"dir": str(top / f"seed{s}"), "config": config, "resume": False})
    return {"top": str(top), "batched": True, "runs": runs}


def _main(method: str, argv, ctx: dict) -> Path:
    args = _parser(method).parse_args(argv)
    quiet.third_party_warnings()  # only when this process is the program itself
    _apply_settings(method, args)
    try:
        _validate_args(method, args)
    except SystemExit as e:  # name the --set / --config item a refused value came from
        msg = str(e.code)
        for key, src in (args.override_sources or {}).items():
            if msg.startswith("--" + key.replace("_", "-") + " "):
                raise SystemExit(f"{src}: {msg}") from None
        raise
    want = _configure_devices(args)
    compile_cache.enable()
    _join_processes(args)
    args.devices = _devices_in_force(want)
    write = jax.process_index() == 0
    mod = METHODS[method]
    plan = _share(lambda: _plan(method, args))
    top, batched = Path(plan["top"]), plan["batched"]
    runs = [_RunDir(method, Path(r["dir"]), r["config"], r["resume"], args, ctx, write)
            for r in plan["runs"]]
    cfg, run0 = runs[0].cfg, runs[0].config["run"]
    budget, options = cfg.budget, runs[0].options
    generations = options["generations"]
    if budget is None and generations is None:
        raise SystemExit(f"[{method}] the run has no limit: give --generations N")
    reached = lambda s: _reached(mod, s, budget, generations)  # noqa: E731
    if run0["fake_eval"]:
        eval_fn = fake_eval_fn
    else:
        from poetjax.evaluate import make_eval_fn  # lazy: needs the physics stack
        eval_fn = make_eval_fn(rollouts=cfg.ga.rollouts, max_steps=int(run0["max_steps"]),
                               devices=args.devices)

    # the state of every run on process 0: restored (batched: at the newest generation all the
    # batch's unfinished seeds have), or initial; then the same on every process
    templates = [mod.init(method_key(method, r.seed), r.cfg) for r in runs]

    def prepare():
        if write and batched and not top.exists():
            top.mkdir(parents=True)
        if write and batched:
            _prepare_run_dir(top, any(r.resume for r in runs), ctx)
            checkpoint.write_json_atomic(top / SEEDS_FILE, {
                "method": method, "seeds": [r.seed for r in runs],
                "runs": [r.run_dir.name for r in runs]})
        for r, template in zip(runs, templates):
            r.prepare(template)
        return [r.resume for r in runs]

    for r, resumed in zip(runs, _share(prepare)):
        r.resume = resumed
    states = [r.restore_newest(t) if write else t for r, t in zip(runs, templates)]
    if batched and write:
        finished = [reached(s) is not None for s in states]
        gens = [int(s.generation) for s, f in zip(states, finished) if not f]
        for i, r in enumerate(runs):
            if not finished[i] and int(states[i].generation) != min(gens):
                states[i] = r.restore_at(states[i], min(gens))
    states = [_broadcast_state(s) for s in states]
    for r, s in zip(runs, states):
        r.start(s)
        if batched and reached(s) is not None:
            r.finish(s, reached(s))  # finished before the kill: its files are rewritten, unchanged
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
                  f"{' (FAKE evaluation)' if run0['fake_eval'] else ''}; backend "
                  f"{jax.default_backend()}, {jax.device_count()} device(s), "
                  f"{jax.process_count()} process(es)", flush=True)
        if method == "poet" and cfg.archive_capacity < cfg.archive_bound(generations):
            print(f"[{method}] warning: archive_capacity {cfg.archive_capacity} < "
                  f"{cfg.archive_bound(generations)} rows the run could need; admissions stop when "
                  f"it is full", flush=True)
    runs = [runs[i] for i in live]
    if batched:
        from poetjax import seeds

        state = seeds.stack([states[i] for i in live])
        step = lambda s: seeds.step(mod, s, cfg, eval_fn, args.seed_batching)  # noqa: E731
        views = lambda h: [seeds.unstack(h, i) for i in range(len(runs))]  # noqa: E731
        pick = lambda m, i: jax.tree.map(lambda x: x[i], m)  # noqa: E731
    else:
        state = states[live[0]]
        views = lambda h: [h]  # noqa: E731
        pick = lambda m, i: m  # noqa: E731
    if not batched and (args.shard or _multi()):  # sharded: the traced step follows the layout
        step = lambda s: mod.step(s, cfg, eval_fn)  # noqa: E731
    elif not batched:  # one run, one process: stored programs (a second start loads them)
        key = method + "|" + json.dumps(runs[0].config["config"], sort_keys=True)
        step = programs.generation_step(mod, cfg, eval_fn, key)
        if write:
            print(f"[{method}] generation program: "
                  + ("loading it from the cache" if step.stored(state) else
                     "tracing and compiling it (a first start takes 30-90 s on a CPU; later "
                     "starts load it)") + f" ({compile_cache.directory()})", flush=True)
    state = _place(state, args, cfg, batched)
    _loop(method, args, runs, state, step, views, pick, budget, generations, options, batched)
    return top


def _reached(mod, state, budget, generations) -> str | None:
    """The limit ``state`` has reached (``"generations"`` first, then ``"budget"``), or None."""
    if generations is not None and int(state.generation) >= generations:
        return "generations"
    if budget is not None and int(mod.evaluations(state)) >= budget:
        return "budget"
    return None


def _limits_text(budget, generations) -> str:
    """The start line's limits, e.g. "1000 generations, no evaluation cap"."""
    gens = "no generation limit" if generations is None else f"{generations} generations"
    cap = "no evaluation cap" if budget is None else f"budget {budget} evaluations"
    return f"{gens}, {cap} (whichever comes first)" if None not in (budget, generations) else (
        f"{gens}, {cap}")


def _render_clips(method: str, runs, per_run, gen: int) -> None:
    """``--render-every``: a clip of the best walker of each population of every run at this
    generation, ``RUN_DIR/clips/gen<G>.gif`` (``poetjax.clips``; real physics, episode keys from
    seed 0 so that clips of successive generations show the same terrains)."""
    from poetjax import clips

    for r, s in zip(runs, per_run):
        if r.done:
            continue
        path = r.run_dir / "clips" / f"gen{gen:05d}.gif"
        t0 = time.perf_counter()
        res = clips.best_walkers_clip(r.mod.final_arrays(s), method, path,
                                      int(r.config["run"]["max_steps"]),
                                      title=f"{method} generation {gen}")
        print(f"[{method}] clip: {res['frames']} frames of {len(res['segments'])} walker(s) -> "
              f"{res['path']} ({time.perf_counter() - t0:.1f} s)", flush=True)


class _Interrupted(Exception):
    """SIGINT or SIGTERM (a cluster's preemption) arrived: save a checkpoint and stop."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Signals:
    """SIGINT / SIGTERM handlers for the generation loop. A signal raises ``_Interrupted`` at once,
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
            raise _Interrupted(signum)

    def protect(self):
        signals = self

        class _Guard:
            def __enter__(self):
                signals.depth += 1

            def __exit__(self, *exc):
                signals.depth -= 1
                if signals.depth == 0 and signals.pending is not None and exc[0] is None:
                    raise _Interrupted(signals.pending)
                return False

        return _Guard()


def _preempted(gen: int, ctx: dict) -> bool:
    """Several processes: whether jax.distributed's preemption notice (SIGTERM to any process) asks
    every process to stop at this generation (``multihost_utils.reached_preemption_sync_point``,
    orbax's preemption mechanism), so that they all save the same one."""
    if not _multi() or ctx.get("no_preemption_sync"):
        return False
    from jax.experimental import multihost_utils as mu

    try:
        return bool(mu.reached_preemption_sync_point(int(gen)))
    except RuntimeError:  # the preemption service is not running in this jax.distributed setup
        ctx["no_preemption_sync"] = True
        return False


def _loop(method, args, runs, state, step, views, pick, budget, generations, options,
          batched) -> None:
    """Generations until every run has reached ``generations`` or spent its ``budget`` (either may
    be None, not both): records, progress, checkpoints. A batched run's seeds advance in lockstep; a
    finished seed's slot is ignored.
    SIGINT (Ctrl-C) and SIGTERM (a cluster's preemption) save a checkpoint of the last complete
    generation and exit with status 128 + the signal's number and a message."""
    # several processes: SIGTERM is left to jax.distributed's preemption notifier (``_preempted``)
    with _Signals((signal.SIGINT,) if _multi() else (signal.SIGINT, signal.SIGTERM)) as sig:
        _loop_body(method, args, runs, state, step, views, pick, budget, generations, options,
                   batched, sig)


def _loop_body(method, args, runs, state, step, views, pick, budget, generations, options,
               batched, sig) -> None:
    mod = METHODS[method]
    host = _to_host(state)
    gen = int(host.generation if host.generation.ndim == 0 else host.generation[0])
    steps_here, t_first_done, evals_first_done, estimated = 0, None, None, False
    per_run = views(host)
    sync = {}
    try:
        while True:
            if _preempted(gen, sync):
                raise _Interrupted(signal.SIGTERM)
            for r, s in zip(runs, per_run):
                why = _reached(mod, s, budget, generations)
                if not r.done and why is not None:
                    r.finish(s, why)
            if all(r.done for r in runs):
                break
            t0 = time.perf_counter()
            new_state, metrics = step(state)
            metrics = jax.device_get(_to_host(metrics))
            new_host = _to_host(new_state)
            dt = time.perf_counter() - t0
            with sig.protect():  # the generation's records are written whole, or not at all
                state, host = new_state, new_host
                per_run = views(host)
                recs = [(r, r.record(s, pick(metrics, i), dt))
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
                if not estimated and runs[0].write:
                    estimated = True
                    print(f"[{method}] estimated duration: ~{_fmt_duration(eta)} more "
                          f"({rate * len(recs):.0f} evaluations/s after compilation, backend "
                          f"{jax.default_backend()})", flush=True)
                    if eta > LONG_RUN_S and jax.default_backend() == "cpu":
                        print(f"[{method}] this is a long run on a CPU; for a quick look use "
                              f"--preset quick (or --preset smoke)", flush=True)
            if runs[0].write:
                print(_progress_line(method, mod, metrics, recs, batched, budget, generations,
                                     dt, eta),
                      flush=True)
            if gen % int(options["checkpoint_every"]) == 0:
                with sig.protect():
                    for r, s in zip(runs, per_run):
                        if not r.done:
                            r.save(s, announce=args.step_delay > 0)
            if args.render_every and gen % int(args.render_every) == 0 and runs[0].write:
                _render_clips(method, runs, per_run, gen)  # a signal may cut a clip, not the run
            if args.step_delay > 0:
                time.sleep(args.step_delay)
    except (KeyboardInterrupt, _Interrupted) as e:
        signum = e.signum if isinstance(e, _Interrupted) else signal.SIGINT
        sig.depth += 1  # a second signal during the save is held, not raised
        for r, s in zip(runs, per_run):
            if not r.done and r.write:
                r.save(s, announce=False)
                r.close()
        name = signal.Signals(signum).name
        gen = int(per_run[0].generation)
        print(f"\n[{method}] {name} received: checkpoint saved at generation {gen}; resume with "
              f"--resume {runs[0].run_dir.parent if batched else runs[0].run_dir}", flush=True)
        raise SystemExit(128 + int(signum))
    for r in runs:
        r.close()


def _progress_line(method, mod, metrics, recs, batched, budget, generations, dt, eta) -> str:
    """One line per generation: generation (of ``generations``), evaluations (of the budget, if
    any; POET: by kind, training / transfer / minimal criterion), pairs, best fitness, ETA
    (a batch: the least-advanced seed's evaluations, the range of pairs, the best over seeds)."""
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
        extra = mod.progress(metrics)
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
    return (f"[{method}] {head} | {evals_txt} | pairs "
            f"{pairs_txt} | best {_fmt(best)} | ANNECS {annecs}{' | ' + extra if extra else ''} "
            f"| {dt:.2f} s | ETA {_fmt_duration(eta)}")


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1] if len(sys.argv) > 1 else "poet", sys.argv[2:])
