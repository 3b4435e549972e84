"""Checks of a run's options before any work: each refusal is a SystemExit naming the flag (or the
config.json field), the value and the allowed range (README "Guarantees").

``args`` is the options namespace of ``flags.parser`` (after ``overrides.apply_to_args``).
"""

from __future__ import annotations

import math
from pathlib import Path

from poetjax import optimizers, poet, stand_in
from poetjax.checks import is_int
from poetjax.run.presets import MAX_STEPS_MAX, SEED_MAX

OPTION_NAMES = ("generations", "checkpoint_every", "keep", "devices")  # config.json options


def invalid(field: str, value, allowed: str, where: str = "") -> SystemExit:
    """The refusal of one value: ``{where}{field} = {value!r} is invalid: must be {allowed}``."""
    return SystemExit(f"{where}{field} = {value!r} is invalid: must be {allowed}")


def check_options(options: dict, where: str = "", style: str = "flag") -> None:
    """Check the run options (``style="flag"``: named as the CLI flags, else as config.json
    ``options.<name>``); raises SystemExit naming the field, the value and the allowed range."""
    def name(key):
        return "--" + key.replace("_", "-") if style == "flag" else f"options.{key}"

    for key, allowed, ok in (
            ("checkpoint_every", "an int >= 1", lambda v: is_int(v) and v >= 1),
            ("keep", "an int >= 1", lambda v: is_int(v) and v >= 1),
            ("devices", "an int >= 1", lambda v: is_int(v) and v >= 1),
            ("generations", "an integer >= 0" if style == "flag" else "null or an integer >= 0",
             lambda v: v is None or (is_int(v) and v >= 0))):
        if not ok(options.get(key)):
            raise invalid(name(key), options.get(key), allowed, where)


def resolve_evaluation(args) -> None:
    """Fold ``--fake-eval`` (the older spelling) into ``args.evaluation`` (None: not given)."""
    fake = getattr(args, "fake_eval", None)
    if fake is None:
        return
    implied = stand_in.EVALUATIONS[1] if fake else stand_in.EVALUATIONS[0]
    if args.evaluation is not None and args.evaluation != implied:
        raise invalid("--fake-eval", fake, f"omitted with --evaluation {args.evaluation}")
    args.evaluation = implied


def check_args(args) -> None:
    """Check every flag's value before anything is read or written (SystemExit naming the flag,
    the value and the allowed range). ``--preset`` and ``--optimizer`` are checked by argparse."""
    if args.seed is not None and not 0 <= args.seed <= SEED_MAX:
        raise invalid("--seed", args.seed, f"an int in [0, {SEED_MAX}]")
    if args.budget is not None and not 1 <= args.budget <= poet.BUDGET_MAX:
        raise invalid("--budget", args.budget, f"an int in [1, {poet.BUDGET_MAX}] (evaluations)")
    if args.max_steps is not None and not 1 <= args.max_steps <= MAX_STEPS_MAX:
        raise invalid("--max-steps", args.max_steps,
                      f"an int in [1, {MAX_STEPS_MAX}] (env steps per episode)")
    if args.render_every is not None and args.render_every < 1:
        raise invalid("--render-every", args.render_every, "an int >= 1 (generations)")
    if not (math.isfinite(args.step_delay) and args.step_delay >= 0):
        raise invalid("--step-delay", args.step_delay, "a finite number of seconds >= 0")
    if args.evaluation is not None and args.evaluation not in stand_in.EVALUATIONS:
        raise invalid("--evaluation", args.evaluation, f"one of {stand_in.EVALUATIONS}")
    check_options({"generations": args.generations,
                   "checkpoint_every": 1 if args.checkpoint_every is None else args.checkpoint_every,
                   "keep": 1 if args.keep is None else args.keep,
                   "devices": 1 if args.devices is None else args.devices})
    if args.resume is not None and args.out is not None and (
            Path(args.out).absolute() != Path(args.resume).absolute()):
        raise invalid("--out", args.out, f"omitted with --resume (the run stays in {args.resume})")
    if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
        raise invalid("--out", args.out, "a directory (a file of that name exists)")


def check_budget(cfg, sources: dict | None = None) -> None:
    """A budget below one generation's evaluations would end the run before it starts."""
    opt, ocfg = optimizers.of(cfg)
    per_gen = int(opt.evaluations_per_generation(ocfg))
    if cfg.budget is not None and int(cfg.budget) < per_gen:
        what = (f"2 x ga.pop_size = {per_gen}" if opt.name == "ga"
                else f"2 x es.antithetic_pairs + 1 = {per_gen}")
        src = (sources or {}).get("budget")
        raise invalid("--budget", int(cfg.budget), f"an int >= {per_gen}, the evaluations of one "
                      f"generation ({what})", "" if src is None else f"{src}: ")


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
        raise invalid("--seeds", text, allowed) from None
    if not out or any(not 0 <= s <= SEED_MAX for s in out):
        raise invalid("--seeds", text, allowed)
    if len(set(out)) != len(out):
        raise invalid("--seeds", text, allowed + ", no seed twice")
    return sorted(out)
