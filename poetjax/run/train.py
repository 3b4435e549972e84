"""``poetjax.train``: one run of a method in one call, the same run the command line makes.

``train("poet", preset="smoke", seed=0)`` runs in memory; with ``out=DIR`` it writes the run
directory ``python -m experiments.poet --preset smoke --seed 0 --out DIR`` writes (the same keys,
config, validation and files). ``main(method, argv)`` is that command line: it parses the flags
and calls ``train`` with them.
"""

from __future__ import annotations

from poetjax import methods
from poetjax.checks import is_int
from poetjax.run import flags, loop, session
from poetjax.run.presets import PRESETS


def _options(name: str, given: dict):
    """The options namespace of ``flags.parser(name)``: its defaults, then ``given`` (by option
    name), each checked as argparse checks a flag's value (type, choices); TypeError if unknown."""
    parser = flags.parser(name)
    args = parser.parse_args([])
    actions = {a.dest: a for a in parser._actions}
    unknown = sorted(set(given) - set(vars(args)))
    if unknown:
        raise TypeError(f"train() got unknown option(s) {unknown} (the run options are "
                        f"{sorted(vars(args))})")
    for key, value in given.items():
        a = actions[key]
        if value is not None and a.type is int and not is_int(value):
            raise SystemExit(f"{key} = {value!r} is invalid: must be an integer")
        if value is not None and a.type is float and not isinstance(value, (int, float)):
            raise SystemExit(f"{key} = {value!r} is invalid: must be a number")
        if value is not None and a.choices is not None and value not in a.choices:
            raise SystemExit(f"{key} = {value!r} is invalid: must be one of {tuple(a.choices)}")
        setattr(args, key, value)
    return args


def train(method, preset: str | None = "smoke", seed: int | None = 0, out=None, overrides=None,
          progress_fn=None, **options) -> session.Trained:
    """Run ``method`` (``"static"``, ``"rri"``, ``"poet"`` or its ``poetjax.methods`` entry) from
    ``preset``'s config with ``seed``'s keys; returns ``(state, records)``: the final state and
    one metrics.jsonl record per generation run (``.run_dir``, ``.config``, ``.cfg`` beside them).

    ``overrides``: settings by their config.json names, nested or dotted (``{"generations": 2,
    "ga.pop_size": 12}``), applied as ``--set`` is; ``out``: the run directory (None: in memory,
    no files; True: the command line's default, ``runs/<method>-<preset>-seed<s>-<time>``);
    ``progress_fn(generation, record)`` after every generation. ``options``: the
    command line's other run options by name (``resume="DIR"``, ``seeds="0-9"``,
    ``render_every=20``, ``devices=1``, ...). ``preset=None`` / ``seed=None``: the command line's
    defaults (paper and 0, or a resumed run's own). Refusals raise SystemExit naming the setting,
    before any work, as the command line refuses them."""
    m = methods.entry(method)
    if preset is not None and preset not in PRESETS:
        raise SystemExit(f"preset = {preset!r} is invalid: must be one of {PRESETS}")
    args = _options(m.name, dict(options, preset=preset, seed=seed,
                                 out=None if out is None or out is True else str(out)))
    args.overrides = overrides
    hooks = None
    if progress_fn is not None:
        batch = args.seeds is not None
        hooks = loop.Hooks(on_generation=lambda gen, recs: progress_fn(
            gen, recs if batch else recs[0]))
    return session.start(m, args, hooks, files=out is not None or args.resume is not None)


def main(method, argv=None):
    """``python -m experiments.<method> ARGV``: returns the run directory (for ``--seeds``, the
    directory holding one run directory per seed)."""
    m = methods.entry(method)
    opts = vars(flags.parser(m.name).parse_args(argv))
    preset, seed, out = opts.pop("preset"), opts.pop("seed"), opts.pop("out")
    return train(m, preset, seed, True if out is None else out, **opts).run_dir
