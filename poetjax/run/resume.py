"""Planning a run before any work: a new run's config.json, or a resumed one's checked config.

On resume only ``--generations``, ``--checkpoint-every``, ``--keep`` and ``--devices`` may change;
any other option given must match the saved config (else the run is refused, naming the differing
fields); every field of the saved config.json is validated first (``read_saved``). ``plan`` decides
every run of one invocation (one run, or a batch of seeds with ``seeds.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
from pathlib import Path

from poetjax import runfiles, stand_in
from poetjax.checks import is_int
from poetjax.methods import METHODS
from poetjax.run import overrides, rundir
from poetjax.run.presets import (CHECKPOINT_EVERY, GENERATIONS, HORIZON, KEEP, LIMITS,
                                 MAX_STEPS_MAX, PRESETS, SEED_MAX, build_config, config_from_saved,
                                 run_limit)
from poetjax.run.validate import OPTION_NAMES, check_budget, check_options, invalid, parse_seeds

RUN_FIELDS = ("seed", "preset", "max_steps", "evaluation", "limit")  # config.json run
LEGACY_RUN_FIELDS = ("fake_eval",)  # written before run.evaluation: true = the stand-in


def run_config(method, args, base_cfg=None) -> dict:
    """The config.json dict of a run of ``method`` (a METHODS entry) from its options
    (``base_cfg``: the config to apply ``--set`` / ``--config`` to instead of the preset's, e.g. a
    resumed run's saved one)."""
    preset = args.preset or "paper"
    cfg = (build_config(method, preset, args.budget, args.optimizer)
           if base_cfg is None else base_cfg)
    sources = getattr(args, "override_sources", None) or {}
    cfg = overrides.apply_to_config(cfg, getattr(args, "config_overrides", None) or {}, sources)
    check_budget(cfg, sources)
    run = {"seed": 0 if args.seed is None else int(args.seed), "preset": preset,
           "max_steps": int(args.max_steps or HORIZON[preset]),
           "evaluation": args.evaluation or stand_in.EVALUATIONS[0], "limit": run_limit(cfg.budget)}
    options = {"generations": int(GENERATIONS[preset] if args.generations is None
                                  else args.generations),
               "checkpoint_every": int(args.checkpoint_every or CHECKPOINT_EVERY[preset]),
               "keep": int(args.keep or KEEP), "devices": int(args.devices or 1)}
    return runfiles.make_run_config(method.name, run, cfg, options)


def _check_run(run: dict, where: str) -> None:
    """config.json ``run``: known fields only, each valid (``run.fake_eval`` of older files too)."""
    if not isinstance(run, dict):
        raise invalid("run", run, "an object", where)
    known = set(RUN_FIELDS) | set(LEGACY_RUN_FIELDS)
    for key in sorted(run):
        if key not in known:
            raise SystemExit(f"{where}unknown field run.{key} (known fields: {sorted(known)})")
    for key, allowed, ok, required in (
            ("seed", f"an int in [0, {SEED_MAX}]", lambda v: is_int(v) and 0 <= v <= SEED_MAX, 1),
            ("preset", f"one of {PRESETS}", lambda v: v in PRESETS, 1),
            ("max_steps", f"an int in [1, {MAX_STEPS_MAX}]",
             lambda v: is_int(v) and 1 <= v <= MAX_STEPS_MAX, 1),
            ("evaluation", f"one of {stand_in.EVALUATIONS}", lambda v: v in stand_in.EVALUATIONS,
             0),
            ("fake_eval", "a bool", lambda v: isinstance(v, bool), 0),
            ("limit", f"one of {LIMITS}", lambda v: v in LIMITS, 1)):
        if key not in run:
            if not required:
                continue
            old = ("; a run directory written before runs were limited by generations (and the "
                   "methods' keys made independent) cannot be resumed by this version"
                   if key == "limit" else "")
            raise SystemExit(f"{where}missing field run.{key} ({allowed}){old}")
        if not ok(run[key]):
            raise invalid(f"run.{key}", run[key], allowed, where)


def read_saved(method, run_dir: Path) -> dict:
    """Read and validate ``run_dir/config.json`` for ``--resume``: the directory must exist and hold
    a run of ``method``; ``run``, ``options`` and ``config`` must have only known fields with valid
    values. Raises SystemExit naming the file, the field, the value and the allowed range."""
    if not run_dir.exists():
        raise invalid("--resume", str(run_dir), "an existing run directory (it does not exist)")
    if not run_dir.is_dir():
        raise invalid("--resume", str(run_dir), "a run directory (it is not a directory)")
    try:
        saved = runfiles.read_config(run_dir)
    except runfiles.CheckpointError as e:
        raise SystemExit(f"--resume = {str(run_dir)!r} is invalid: {e}") from None
    where = f"cannot resume {run_dir}: {run_dir / runfiles.CONFIG_FILE}: "
    if saved["method"] not in METHODS:
        raise invalid("method", saved["method"], f"one of {sorted(METHODS)}", where)
    if saved["method"] != method.name:
        raise SystemExit(str(runfiles.ConfigMismatchError(
            run_dir, [("method", saved["method"], method.name)])))
    _check_run(saved["run"], where)
    options = saved.get("options", {})
    if not isinstance(options, dict):
        raise invalid("options", options, "an object", where)
    for key in sorted(options):
        if key not in OPTION_NAMES:
            raise SystemExit(f"{where}unknown field options.{key} (known fields: "
                             f"{list(OPTION_NAMES)})")
    check_options({"checkpoint_every": 1, "keep": 1, "generations": None, "devices": 1,
                   **options}, where, style="config")
    try:
        cfg = config_from_saved(method, saved)
    except (runfiles.CheckpointError, ValueError, TypeError) as e:
        raise SystemExit(f"{where}config: {e}") from None
    run = saved["run"]
    if run["limit"] != run_limit(cfg.budget):
        raise invalid("run.limit", run["limit"], f"{run_limit(cfg.budget)!r} (config.budget is "
                      f"{cfg.budget})", where)
    if cfg.budget is None and options.get("generations") is None:
        raise invalid("options.generations", None, "an integer >= 0 (config.budget is None: the "
                      "generations are the run's only limit)", where)
    return saved


def _as_saved(requested: dict, saved: dict) -> dict:
    """``requested`` with its ``run.evaluation`` spelled as ``saved`` records it (an older run
    directory's ``run.fake_eval``, or nothing for the physics), for the identity comparison."""
    run = dict(requested["run"])
    evaluation = run.pop("evaluation")
    if "evaluation" in saved["run"]:
        run["evaluation"] = evaluation
    elif "fake_eval" in saved["run"]:
        run["fake_eval"] = evaluation == "stand-in"
    elif evaluation != stand_in.EVALUATIONS[0]:
        run["evaluation"] = evaluation  # differs from the physics the old file means
    return dict(requested, run=run)


def resume_config(method, args, run_dir: Path) -> dict:
    """The saved config of ``run_dir`` with the changeable options of ``args`` applied; identity
    options given must match it (SystemExit naming the differing fields)."""
    saved = read_saved(method, run_dir)
    identity_flags = any(v is not None for v in (args.seed, args.preset, args.budget,
                                                 args.max_steps, args.evaluation, args.optimizer))
    if identity_flags or getattr(args, "config_overrides", None):
        merged = argparse.Namespace(**vars(args))
        merged.seed = saved["run"]["seed"] if args.seed is None else args.seed
        for flag in ("preset", "max_steps"):
            if getattr(merged, flag) is None:
                setattr(merged, flag, saved["run"][flag])
        if merged.evaluation is None:
            merged.evaluation = stand_in.evaluation_of(saved["run"])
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
            runfiles.check_config(run_dir, _as_saved(run_config(method, merged, base), saved))
        except runfiles.ConfigMismatchError as e:
            raise SystemExit(str(e)) from None
    options = dict(saved.get("options", {}))
    for flag in OPTION_NAMES:
        if getattr(args, flag) is not None:
            options[flag] = getattr(args, flag)
    options.setdefault("checkpoint_every", CHECKPOINT_EVERY[saved["run"]["preset"]])
    options.setdefault("keep", KEEP)
    options.setdefault("generations", None)
    options.setdefault("devices", 1)  # config.json written before the device count was recorded
    check_options(options)
    return dict(saved, options=options)


def _resume_plan(method, args, top: Path) -> dict:
    seeds_file = top / runfiles.SEEDS_FILE
    if not seeds_file.is_file():
        if args.seeds is not None:
            raise invalid("--seeds", args.seeds, f"omitted when resuming a single run ({top} "
                          f"holds no {runfiles.SEEDS_FILE})")
        return {"top": str(top), "batched": False,
                "runs": [{"dir": str(top), "config": resume_config(method, args, top),
                          "resume": True}]}
    try:
        batch = json.loads(seeds_file.read_text())
        names, listed = list(batch["runs"]), [int(s) for s in batch["seeds"]]
        if batch["method"] != method.name or len(names) != len(listed):
            raise ValueError(f"method {batch['method']!r}, {len(names)} runs for "
                             f"{len(listed)} seeds")
    except (ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"cannot resume {top}: {seeds_file} is damaged or not a "
                         f"{method.name} batch ({e})") from None
    if args.seeds is not None and parse_seeds(args.seeds) != listed:
        raise SystemExit(f"--seeds = {args.seeds!r} does not match the batch in {top} "
                         f"(seeds {listed})")
    runs = [{"dir": str(top / n), "config": resume_config(method, args, top / n),
             "resume": True} for n in names]
    return {"top": str(top), "batched": True, "runs": runs}


def plan(method, args, files: bool = True) -> dict:
    """Every run of this invocation, decided (on process 0) before any work: ``{"top": dir,
    "batched": bool, "runs": [{"dir", "config", "resume"}, ...]}``; ``method``: a METHODS entry.
    ``files=False`` (a run in memory): no directories (``top`` and every ``dir`` None)."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    if args.resume is not None:
        return _resume_plan(method, args, Path(args.resume))
    if args.seeds is None:
        config = run_config(method, args)
        run = config["run"]
        top = None if not files else Path(args.out or Path("runs") / (
            f"{method.name}-{run['preset']}-seed{run['seed']}-{stamp}"))
        if files:
            rundir.check_new(top)
        return {"top": top and str(top), "batched": False,
                "runs": [{"dir": top and str(top), "config": config, "resume": False}]}
    if args.seed is not None:
        raise invalid("--seed", args.seed, "omitted with --seeds (the batch's seeds)")
    listed = parse_seeds(args.seeds)
    preset = args.preset or "paper"
    top = None if not files else Path(args.out or Path("runs") / (
        f"{method.name}-{preset}-seeds{listed[0]}-{listed[-1]}-{stamp}"))
    if files:
        rundir.check_new(top)
    runs = []
    for s in listed:
        config = run_config(method, argparse.Namespace(**dict(vars(args), seed=s)))
        d = top and top / f"seed{s}"
        if files:
            rundir.check_new(d)
        runs.append({"dir": d and str(d), "config": config, "resume": False})
    return {"top": top and str(top), "batched": True, "runs": runs}
