"""A run directory's files: every name, config.json, the readers, and checked atomic writes.

``config.json`` layout: ``{"format_version", "poetjax_version", "method", "run": {...},
"config": {...}, "options": {...}}``. ``method``, ``run`` (seed, preset, horizon, ...) and ``config``
(the method's config dataclass as a dict) define the run's trajectory; their SHA-256 (the
*fingerprint*) is stored in every checkpoint, so a checkpoint can only be restored under the config
that wrote it. ``options`` (e.g. the generation limit, checkpoint interval) may change on resume.

The other files: ``metrics.jsonl`` (one JSON object per generation; a record cut by a kill ends
it), ``checkpoints/`` (orbax, ``poetjax.checkpoint``), ``quarantine/`` (refused checkpoints),
``lineage.json``, ``final_population.npz``, ``morphologies.bin`` (``poetjax.analysis.history``),
``clips/``, ``starts.jsonl`` (one line per start or resume: the generation it started from, the
machine, ``host``, and the code, ``poetjax.run.rundir.source``; XLA:CPU's round-off depends on the CPU model, so these say which
generations reproduce where) and, above a batch of seeds' run directories, ``seeds.json``. The
run library writes them (``poetjax.run.rundir.RunDir``); the analysis reads them with the
readers here. Nothing here imports jax, so a program can read a run directory before jax starts.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import math
import os
import platform
import shutil
import tempfile
from pathlib import Path
from typing import Any

import poetjax

FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"
QUARANTINE_DIR = "quarantine"
METRICS_FILE = "metrics.jsonl"
MORPHOLOGIES_FILE = "morphologies.bin"
LINEAGE_FILE = "lineage.json"
FINAL_FILE = "final_population.npz"
CLIPS_DIR = "clips"
SEEDS_FILE = "seeds.json"  # marks a batched-seeds directory: {"method", "seeds", "runs"}
STARTS_FILE = "starts.jsonl"  # one line per start or resume: where its generations ran
IDENTITY_KEYS = ("method", "run", "config")


class CheckpointError(RuntimeError):
    """A checkpoint or run directory is missing, corrupted, or does not match what is expected."""


class NoCheckpointError(CheckpointError):
    """A run directory holds no (committed) checkpoint at all."""


class CheckpointSaveError(CheckpointError):
    """A checkpoint (or another run file) could not be written: disk full, read-only, ..."""


class ConfigMismatchError(CheckpointError):
    """Resuming with a config that differs from the run's saved config.json."""

    def __init__(self, run_dir, diffs):
        self.diffs = diffs  # list of (field, saved, requested)
        lines = "\n".join(f"  {f}: saved {s!r}, requested {r!r}" for f, s, r in diffs)
        super().__init__(
            f"refusing to resume {run_dir}: the requested config differs from its {CONFIG_FILE} in "
            f"{len(diffs)} field(s) ({', '.join(d[0] for d in diffs)}):\n{lines}\n"
            f"Resume without these flags to continue the saved run, or start a new run directory.")


def config_to_dict(cfg) -> dict:
    """A (nested) config dataclass as a plain JSON-friendly dict."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(cls, d: dict):
    """Rebuild a (nested) frozen config dataclass ``cls`` from ``config_to_dict`` output.

    Nested dataclass fields are recognised by their default (``default_factory``) type. Unknown keys
    raise ``CheckpointError`` naming them; missing keys take the class default.
    """
    if not isinstance(d, dict):
        raise CheckpointError(f"{cls.__name__}: the saved config must be an object of fields, got "
                              f"{type(d).__name__} {d!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise CheckpointError(f"{cls.__name__}: unknown config field(s) {unknown} in saved config "
                              f"(known fields: {sorted(fields)})")
    kwargs = {}
    for name, value in d.items():
        f = fields[name]
        default = (f.default_factory() if f.default_factory is not dataclasses.MISSING
                   else f.default)
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = config_from_dict(type(default), value)
        kwargs[name] = value
    return cls(**kwargs)


def _flatten(d: Any, prefix: str = "") -> dict:
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def diff_configs(saved: dict, requested: dict) -> list:
    """Dotted field names whose values differ: [(field, saved value, requested value)]."""
    a, b = _flatten(saved), _flatten(requested)
    missing = object()
    diffs = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, missing), b.get(k, missing)
        if va is missing or vb is missing or va != vb:
            diffs.append((k, None if va is missing else va, None if vb is missing else vb))
    return diffs


def fingerprint(config: dict) -> str:
    """SHA-256 of the identity part (method, run, config) of a config.json dict."""
    ident = {k: config.get(k) for k in IDENTITY_KEYS}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def file_mode() -> int:
    """The permission bits a plain ``open(path, "w")`` gives a new file: 0o666 less the umask
    (``tempfile.mkstemp``, used for atomic writes, makes files 0o600, owner-only)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_json_atomic(path, obj) -> None:
    """Write JSON to ``path`` atomically (temporary file in the same directory, then replace),
    with the permissions of a plain ``open`` under the user's umask (``file_mode``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, file_mode())
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=True, allow_nan=False)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def make_run_config(method: str, run: dict, config, options: dict | None = None) -> dict:
    """The config.json dict for a run (``config``: the method's config dataclass)."""
    return {"format_version": FORMAT_VERSION, "poetjax_version": poetjax.__version__,
            "method": method, "run": dict(run), "config": config_to_dict(config),
            "options": dict(options or {})}


def write_config(run_dir, config: dict) -> None:
    """Write ``run_dir/config.json`` atomically."""
    write_json_atomic(Path(run_dir) / CONFIG_FILE, config)


def read_config(run_dir) -> dict:
    """Read and check ``run_dir/config.json``; raises CheckpointError if missing or unreadable."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"{run_dir} is not a run directory: {CONFIG_FILE} not found")
    try:
        config = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{path} is unreadable or corrupted: {e}") from e
    if not isinstance(config, dict) or any(k not in config for k in IDENTITY_KEYS):
        raise CheckpointError(f"{path}: not a poetjax run config (needs keys {IDENTITY_KEYS})")
    if config.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format_version {config.get('format_version')!r} is not "
                              f"supported (this poetjax writes {FORMAT_VERSION})")
    return config


def check_config(run_dir, requested: dict) -> dict:
    """Compare the identity part of a requested config.json dict with the saved one.

    Returns the saved config; raises ``ConfigMismatchError`` naming every differing field.
    """
    saved = read_config(run_dir)
    diffs = diff_configs({k: saved.get(k) for k in IDENTITY_KEYS},
                         {k: requested.get(k) for k in IDENTITY_KEYS})
    if diffs:
        raise ConfigMismatchError(run_dir, diffs)
    return saved


def check_writable(directory) -> None:
    """Create ``directory`` if needed and prove it is writable (a probe file is written, synced and
    removed); raises ``CheckpointSaveError`` naming the path and the OS error otherwise."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=".write-probe.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(b"poetjax")
                f.flush()
                os.fsync(f.fileno())
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except OSError as e:
        raise CheckpointSaveError(
            f"{directory} is not writable ({describe_os_error(e)}); a run needs a writable run "
            f"directory for its checkpoints, metrics and results") from e


def describe_os_error(e: OSError) -> str:
    name = errno.errorcode.get(e.errno, "") if e.errno else ""
    return f"{type(e).__name__}{' ' + name if name else ''}: {e.strerror or e}"


def free_bytes(directory) -> int:
    """Free bytes on the file system holding ``directory`` (its nearest existing parent)."""
    d = Path(directory).absolute()
    while not d.exists() and d != d.parent:
        d = d.parent
    return int(shutil.disk_usage(d).free)


def _complete_lines(path: Path, skip_cut: bool = False):
    """(line, record) of a JSON-lines file up to the first unparsable line (a record cut by a
    kill), or with ``skip_cut`` past every such line (a file only ever appended to)."""
    if not path.exists():
        return
    for line in path.read_text().splitlines():
        try:
            yield line, json.loads(line)
        except ValueError:
            if not skip_cut:
                return


def read_metrics(run_dir) -> list[dict]:
    """The complete records of ``run_dir/metrics.jsonl`` ([] if it does not exist)."""
    return [rec for _, rec in _complete_lines(Path(run_dir) / METRICS_FILE)]


def cpu_model() -> str | None:
    """The CPU's model name (Linux ``/proc/cpuinfo``; else ``platform.processor()``), or None."""
    try:
        with open("/proc/cpuinfo") as f:
            name = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")),
                        None)
    except OSError:
        name = None
    return name or platform.processor() or None


def vector_isa() -> str | None:
    """The widest x86 vector extension the CPU reports (``/proc/cpuinfo`` flags), or None:
    XLA:CPU compiles for it, so it is what makes the round-off of two machines differ."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((set(ln.split(":", 1)[1].split()) for ln in f
                          if ln.startswith(("flags", "Features"))), set())
    except OSError:
        return None
    return next((x for x in ("avx512f", "avx2", "avx", "sse4_2", "asimd") if x in flags), None)


def host() -> dict:
    """The machine a run's generations run on: CPU model, vector extension, architecture,
    Python (the caller adds jax's versions, backend and devices)."""
    return {"cpu": cpu_model(), "vector_isa": vector_isa(), "machine": platform.machine() or None,
            "python": platform.python_version()}


def append_start(run_dir, entry: dict) -> None:
    """Append one start's (or resume's) line to ``run_dir/starts.jsonl``."""
    path = Path(run_dir) / STARTS_FILE
    cut = path.exists() and path.stat().st_size and not path.read_bytes().endswith(b"\n")
    with open(path, "a") as f:  # a line cut by a kill stays a line of its own
        f.write(("\n" if cut else "") + json.dumps(entry, sort_keys=True) + "\n")


def read_starts(run_dir) -> list[dict]:
    """The lines of ``run_dir/starts.jsonl`` that parse (a line cut by a kill is skipped; [] if
    there is no file: a run from before it)."""
    return [rec for _, rec in _complete_lines(Path(run_dir) / STARTS_FILE, skip_cut=True)]


def count_records(path) -> int:
    """How many complete records metrics.jsonl at ``path`` holds (0 if missing); reads only."""
    return sum(1 for _ in _complete_lines(Path(path)))


def committed_steps(run_dir) -> list:
    """The committed checkpoint steps of a run directory (integer-named step directories)."""
    d = Path(run_dir) / CHECKPOINT_DIR
    if not d.is_dir():
        return []
    return sorted(int(c.name) for c in d.iterdir() if c.is_dir() and c.name.isdigit())


def status(path) -> str:
    """'missing', 'finished' or 'unfinished' (has a config but did not reach its generations /
    budget, or has no final population)."""
    path = Path(path)
    if not (path / CONFIG_FILE).exists():
        return "missing"
    if not (path / FINAL_FILE).exists():
        return "unfinished"
    cfg = read_config(path)
    metrics = read_metrics(path)
    if not metrics:
        return "unfinished"
    last = metrics[-1]
    cap = (cfg.get("options") or {}).get("generations")
    budget = cfg["config"].get("budget")
    if (budget is not None and last["evaluations"] >= budget) or (cap is not None and
                                                                  last["generation"] >= cap):
        return "finished"
    return "unfinished"


def truncate_metrics(path, generation: int) -> int:
    """Keep the complete metrics.jsonl records with generation <= ``generation``; returns how many.

    Stops at the first unparsable line (a record cut by a kill). Rewritten atomically.
    """
    path = Path(path)
    if not path.exists():
        return 0
    kept = [line for line, rec in _complete_lines(path)
            if rec.get("generation", math.inf) <= generation]
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".metrics.", suffix=".tmp")
    os.fchmod(fd, file_mode())  # as a plain open would (mkstemp: 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("".join(line + "\n" for line in kept))
    os.replace(tmp, path)
    return len(kept)


def save_npz_atomic(path, arrays: dict) -> None:
    """``np.savez`` to ``path`` atomically, with a plain ``open``'s permissions."""
    import numpy as np

    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.npz")
    os.fchmod(fd, file_mode())  # as a plain open would (mkstemp: 0o600)
    os.close(fd)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
