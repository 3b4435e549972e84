"""``--set dotted.field=value`` and ``--config FILE.json``: every setting of a run from the command
line, on top of a preset.

Names are config.json's: a field of the method's config dataclass by its dotted path
(``ga.pop_size``, ``mc_high``, ``es.sigma``; ``config.`` may prefix it), or a run option
(``max_steps``, ``seed``, ``generations``, ``checkpoint_every``, ``keep``, ``devices``, ``budget``,
``optimizer``, ``preset``, ``evaluation``; ``run.`` / ``options.`` may prefix it), which acts as the flag of the
same name. Layering, lowest
first: the preset, ``--config FILE``, then the flags and ``--set`` (a flag and a ``--set`` of the
same field that disagree are refused). ``--set`` values are strings parsed to the field's type
(``int``, ``float``, ``bool`` as true/false, ``none``/``null`` where a field may be None, a JSON
list for ``es.legs``); ``--config`` values are JSON values taken as they are. Ranges are checked by
the config dataclasses' own validators (``GAConfig.pop_size = 0 is invalid: must be ...``) and the
run library's flag checks (``validate``); every refusal names the ``--set`` / ``--config`` item it came from.

A ``--config`` file is either a run's config.json (its ``method`` must match; its
``format_version`` / ``poetjax_version`` are ignored) or a JSON object of settings, nested or
dotted: ``{"ga": {"pop_size": 12}, "mc_high": 250, "max_steps": 80}``. ``poetjax.train``'s
``overrides`` is such an object too (values taken as they are), applied as ``--set`` is.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import typing
from pathlib import Path

from poetjax.run.presets import PRESETS
from poetjax.stand_in import EVALUATIONS

# run options settable by name -> (the argparse attribute, its kind); each acts as its flag
ARG_KEYS = {
    "seed": "int", "max_steps": "int", "budget": "int", "optimizer": "str", "preset": "str",
    "generations": "int|None", "checkpoint_every": "int", "keep": "int", "devices": "int",
    "evaluation": "str", "fake_eval": "bool",
}
SECTIONS = ("config.", "run.", "options.")
IGNORED_FILE_KEYS = ("format_version", "poetjax_version")


DERIVED_KEYS = ("run.limit",)  # config.json entries computed from the settings


def _refuse(source: str, why: str) -> SystemExit:
    return SystemExit(f"{source} is invalid: {why}")


def config_fields(cls, prefix: str = "") -> dict:
    """Dotted field name -> kind string (``int``, ``float``, ``int|None``, ...) of a (nested)
    config dataclass; nested dataclasses contribute their own fields (``ga.pop_size``)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        default = (f.default_factory() if f.default_factory is not dataclasses.MISSING
                   else f.default)
        if dataclasses.is_dataclass(default):
            out.update(config_fields(type(default), f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = _kind(hints[f.name])
    return out


def _kind(tp) -> str:
    args = typing.get_args(tp)
    optional = type(None) in args
    base = [a for a in args if a is not type(None)] if args else [tp]
    name = {int: "int", float: "float", bool: "bool", str: "str", tuple: "list"}.get(
        typing.get_origin(base[0]) or base[0], "json")
    return name + ("|None" if optional else "")


def parse_value(kind: str, raw, source: str, text: bool = True):
    """``raw`` as a value of ``kind``: a ``--set`` string (``text``) is parsed; a JSON value from
    ``--config`` is taken as it is (lists as tuples), for the validators to check."""
    if not text:
        return tuple(raw) if kind.startswith("list") and isinstance(raw, list) else raw
    text = raw.strip()
    if kind.endswith("|None") and text.lower() in ("none", "null"):
        return None
    base = kind.split("|")[0]
    try:
        if base == "int":
            return int(text.replace("_", ""))
        if base == "float":
            v = float(text)
            if not math.isfinite(v):
                raise ValueError
            return v
        if base == "bool":
            low = text.lower()
            if low in ("true", "1", "yes"):
                return True
            if low in ("false", "0", "no"):
                return False
            raise ValueError
        if base == "str":
            return text
        value = json.loads(text)
        if base == "list":
            if not isinstance(value, list):
                raise ValueError
            return tuple(value)
        return value
    except ValueError:
        allowed = {"int": "an int", "float": "a finite number", "bool": "true or false",
                   "list": "a JSON list, e.g. [8,34,6.4,34,8,34,6.4,34]"}.get(base, "JSON")
        raise _refuse(source, f"must be {allowed}"
                      + (" or none" if kind.endswith("|None") else "")) from None


def _json_kind_ok(kind: str, value) -> bool:
    if value is None:
        return kind.endswith("|None")
    base = kind.split("|")[0]
    if base == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if base == "bool":
        return isinstance(value, bool)
    return isinstance(value, str) if base == "str" else True


def parse_set(item: str) -> tuple[str, str]:
    """``"ga.pop_size=12"`` -> ``("ga.pop_size", "12")``; SystemExit naming it when malformed."""
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
        raise _refuse(f"--set {item!r}", "must be FIELD=VALUE, e.g. --set ga.pop_size=64")
    return key.strip(), value


def read_config_file(path: str, method: str) -> list[tuple[str, object, str]]:
    """The settings of a ``--config`` file as ``[(dotted name, JSON value, source)]``."""
    p = Path(path)
    source = f"--config {path}"
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise _refuse(source, "the file does not exist") from None
    except (OSError, ValueError) as e:
        raise _refuse(source, f"not readable JSON ({e})") from None
    if not isinstance(data, dict):
        raise _refuse(source, "must hold a JSON object of settings")
    if "method" in data:
        if data["method"] != method:
            raise _refuse(source, f"it is a {data['method']!r} run's config, this program runs "
                                  f"{method!r}")
        data = {k: v for k, v in data.items() if k != "method"}
    data = {k: v for k, v in data.items() if k not in IGNORED_FILE_KEYS}
    # run.limit is derived from the budget (which governs), not a setting of its own
    return [f for f in flatten(data, lambda name: f"{source}: {name}")
            if f[0] not in DERIVED_KEYS]


def flatten(data: dict, source, prefix: str = "") -> list[tuple[str, object, str]]:
    """A nested JSON object of settings as ``[(dotted name, value, source(name))]``."""
    flat: list = []
    for k, v in data.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            flat += flatten(v, source, name + ".")
        else:
            flat.append((name, v, source(name)))
    return flat


def _resolve(name: str, fields: dict, source: str) -> tuple[str, str]:
    """(``"arg"`` or ``"config"``, canonical name) of a setting; unknown names are refused with the
    closest known ones. A bare name that is both (``budget``, ``optimizer``) is the flag."""
    if name.startswith("config.") and name[len("config."):] in fields:
        return "config", name[len("config."):]
    for s in ("run.", "options."):
        if name.startswith(s) and name[len(s):] in ARG_KEYS:
            return "arg", name[len(s):]
    if name in ARG_KEYS:
        return "arg", name
    if name in fields:
        return "config", name
    bare = name.split(".", 1)[1] if name.startswith(SECTIONS) else name
    known = sorted(set(fields) | set(ARG_KEYS))
    close = difflib.get_close_matches(bare, known, n=3)
    hint = f"; did you mean {' or '.join(close)}?" if close else ""
    raise _refuse(source, f"unknown field {name!r}{hint} (known: the method's config fields as "
                          f"config.json shows them, e.g. ga.pop_size, and the run options "
                          f"{sorted(ARG_KEYS)})")


def apply_to_args(method, args) -> None:
    """Fold ``args.config_file``, ``args.set`` and ``args.overrides`` (a dict: ``poetjax.train``'s)
    into ``args``: run options onto their flag attributes, config fields into
    ``args.config_overrides`` (``{dotted: value}``, applied by ``apply_to_config``);
    ``args.override_sources`` maps each to the item it came from. ``method``: a METHODS entry."""
    fields = config_fields(method.Config)
    items: list = []
    if getattr(args, "config_file", None):
        items += [(n, v, s, "file") for n, v, s in read_config_file(args.config_file, method.name)]
    for item in getattr(args, "set", None) or []:
        key, raw = parse_set(item)
        items.append((key, raw, f"--set {item}", "set"))
    given = getattr(args, "overrides", None) or {}
    if not isinstance(given, dict):
        raise _refuse("overrides", f"must be a dict of settings, not {type(given).__name__}")
    items += [(n, v, s, "dict") for n, v, s in flatten(given, lambda name: f"overrides[{name!r}]")]
    config, sources = {}, {}
    for name, raw, source, origin in items:
        where, key = _resolve(name, fields, source)
        if where == "config":
            config[key] = parse_value(fields[key], raw, source, origin == "set")
            sources[key] = source
            continue
        value = parse_value(ARG_KEYS[key], raw, source, origin == "set")
        if origin != "set" and not _json_kind_ok(ARG_KEYS[key], value):
            raise _refuse(source, f"must be {ARG_KEYS[key].replace('|None', ' or null')}")
        if key in ("preset", "optimizer", "evaluation") and value is not None and not isinstance(value, str):
            raise _refuse(source, "must be a string")
        current = getattr(args, key, None)
        if current is not None and key not in sources:  # the flag itself was given
            if origin == "file":
                continue  # an explicit flag wins over the file
            if current != value:
                flag = "--" + key.replace("_", "-")
                raise _refuse(source, f"it disagrees with {flag} {current} (give one of them)")
        # else: --set wins over the file, a later --set over an earlier one
        setattr(args, key, value)
        sources[key] = source
    if "preset" in sources and args.preset is not None and args.preset not in PRESETS:
        raise _refuse(sources["preset"], f"preset must be one of {PRESETS}")
    if "evaluation" in sources and args.evaluation not in EVALUATIONS:
        raise _refuse(sources["evaluation"], f"evaluation must be one of {EVALUATIONS}")
    args.config_overrides = config
    args.override_sources = sources


def apply_to_config(cfg, overrides: dict, sources: dict):
    """``cfg`` with the dotted ``overrides`` replaced (nested dataclasses rebuilt), checked by the
    dataclasses' validators; SystemExit naming the ``--set`` / ``--config`` item on a refusal."""
    if not overrides:
        return cfg
    nested: dict = {}
    for name, value in overrides.items():
        d = nested
        *parents, last = name.split(".")
        for p in parents:
            d = d.setdefault(p, {})
        d[last] = value

    def rebuild(obj, changes):
        kw = {}
        for k, v in changes.items():
            kw[k] = rebuild(getattr(obj, k), v) if isinstance(v, dict) else v
        return dataclasses.replace(obj, **kw)

    try:
        return rebuild(cfg, nested)
    except (ValueError, TypeError) as e:
        msg = str(e)
        named = [s for n, s in sources.items() if n in overrides and (
            f".{n.split('.')[-1]} =" in msg or f".{n.split('.')[-1]} " in msg)]
        where = ", ".join(named) if named else ", ".join(sources[n] for n in overrides)
        raise SystemExit(f"{where}: {msg}") from None
