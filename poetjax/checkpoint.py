"""Run directories and checkpoints (orbax) for POET / Static / RRI runs.

A run directory holds::

    config.json       the run config (see ``write_config``) with a format/version tag
    checkpoints/<g>/  orbax checkpoints of the whole state pytree after g generations (last k kept)
    metrics.jsonl, lineage.json, final_population.npz   written by experiments/runner.py

``config.json`` layout: ``{"format_version", "poetjax_version", "method", "run": {...},
"config": {...}, "options": {...}}``. ``method``, ``run`` (seed, preset, horizon, ...) and ``config``
(the method's config dataclass as a dict) define the run's trajectory; their SHA-256 (the
*fingerprint*) is stored in every checkpoint, so a checkpoint can only be restored under the config
that wrote it. ``options`` (e.g. the generation limit, checkpoint interval) may change on resume.

Atomicity: checkpoints are saved synchronously by orbax, which writes a step into a temporary
directory and renames it into place when complete; an interrupted save leaves only a temporary
directory, which is ignored (and cleaned up), so the previous checkpoint stays the latest usable
one. JSON files are written to a temporary file and ``os.replace``-d.

Integrity: every checkpoint's metadata holds a SHA-256 digest of the state's arrays (names, dtypes,
shapes, bytes), checked after restoring, so a bit flip in an array file is caught as well as a
truncated or missing file. ``Checkpointer.restore_newest`` restores the newest checkpoint that
passes every check and reports the refused newer ones; ``quarantine`` moves those out of the way
(into ``run_dir/quarantine/``, never deleting them) so that a resumed run can save its own.

Disk space and permissions: ``check_writable`` probes a directory before a run starts; ``save``
checks the free space first and turns any failure (``ENOSPC``, ``EACCES``, ...) into a
``CheckpointSaveError`` naming the directory; the previous checkpoints stay intact.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

import poetjax

FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"
QUARANTINE_DIR = "quarantine"
FREE_SPACE_MARGIN = 1 << 20  # bytes of free space kept beyond a checkpoint's size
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


# --------------------------------------------------------------------------------------------------
# Config <-> JSON
# --------------------------------------------------------------------------------------------------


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


def state_nbytes(tree) -> int:
    """Bytes of the arrays of a pytree (about a checkpoint's size on disk)."""
    return int(sum(np.dtype(x.dtype).itemsize * int(np.prod(np.shape(x)))
                   for x in jax.tree.leaves(tree)))


def state_digest(tree) -> str:
    """SHA-256 of a pytree's arrays: leaf paths, dtypes, shapes and bytes, in tree order."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(jax.device_get(tree))[0]:
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype.str}|{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------------


def _leaf_specs(tree) -> dict:
    """{dotted path: (shape, dtype str)} of a pytree (state or orbax metadata tree)."""
    if hasattr(tree, "tree"):  # orbax TreeMetadata
        tree = tree.tree
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = ".".join(str(getattr(p, "name", getattr(p, "key", getattr(p, "idx", p))))
                        for p in path)
        out[name] = (tuple(leaf.shape), str(np.dtype(leaf.dtype)))
    return out


class Checkpointer:
    """Saves / restores the state pytree of one run directory (``run_dir/checkpoints``).

    ``fingerprint`` (see ``fingerprint``) is stored with every checkpoint and checked on restore.
    Saves are synchronous and atomic; the ``max_to_keep`` newest are kept. ``cleanup_tmp``: delete
    the temporary directories of interrupted saves on opening (only for the process that owns the
    run, i.e. the runner: a reader of a live run must not delete a save in progress).
    """

    def __init__(self, run_dir, fingerprint: str, max_to_keep: int = 3, cleanup_tmp: bool = False):
        self.run_dir = Path(run_dir)
        self.directory = (self.run_dir / CHECKPOINT_DIR).absolute()
        self.fingerprint = fingerprint
        self.max_to_keep = int(max_to_keep)
        self.cleanup_tmp = bool(cleanup_tmp)
        self._open()

    def _open(self) -> None:
        import orbax.checkpoint as ocp

        self._ocp = ocp
        # In a multi-process run only this process (the runner's process 0) checkpoints: the state
        # it saves is gathered to host numpy first, so orbax must not wait for the other processes.
        me = jax.process_index()
        multi = ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})
        opts = ocp.CheckpointManagerOptions(max_to_keep=self.max_to_keep, create=True,
                                            enable_async_checkpointing=False,
                                            cleanup_tmp_directories=self.cleanup_tmp,
                                            multiprocessing_options=multi)
        self._mngr = ocp.CheckpointManager(
            self.directory, options=opts,
            item_handlers={"state": ocp.StandardCheckpointHandler(),
                           "meta": ocp.JsonCheckpointHandler()})

    def all_steps(self) -> list:
        return list(self._mngr.all_steps())

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def save(self, step: int, state) -> None:
        """Save ``state`` as checkpoint ``step`` (blocking; overwrites nothing: an existing step is
        kept as it is).

        Raises ``CheckpointSaveError`` naming the directory when there is not enough free space for
        it (checked first) or when writing fails (disk full, read-only, ...); the checkpoints saved
        before stay intact (an unfinished save is only a temporary directory, ignored on restore).
        """
        ocp = self._ocp
        if step in self.all_steps():
            return
        latest = self.latest_step()
        last = "none" if latest is None else f"latest: {latest}"
        intact = (f"the previous checkpoints ({last}) are intact; fix the cause and resume the run "
                  f"from the latest one")
        need = state_nbytes(state) + FREE_SPACE_MARGIN
        try:
            free = free_bytes(self.directory)
        except OSError:
            free = None
        if free is not None and free < need:
            raise CheckpointSaveError(
                f"cannot save checkpoint {step} to {self.directory}: not enough free space "
                f"({free / 1e6:.1f} MB free, about {need / 1e6:.1f} MB needed); {intact}")
        meta = {"format_version": FORMAT_VERSION, "poetjax_version": poetjax.__version__,
                "fingerprint": self.fingerprint, "step": int(step), "digest": state_digest(state)}
        try:
            self._mngr.save(int(step), args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                               meta=ocp.args.JsonSave(meta)))
            self._mngr.wait_until_finished()
        except Exception as e:  # noqa: BLE001 - orbax may wrap the OSError
            cause = describe_os_error(e) if isinstance(e, OSError) else f"{type(e).__name__}: {e}"
            raise CheckpointSaveError(f"cannot save checkpoint {step} to {self.directory} "
                                      f"({cause}); {intact}") from e

    def restore(self, template, step: int | None = None):
        """Restore checkpoint ``step`` (default: the latest) into the structure of ``template``.

        Raises CheckpointError if there is none, if it was written by another config (fingerprint),
        another format version, if its arrays do not match the template's names/shapes/dtypes, or if
        it cannot be read (corrupted or incomplete).
        """
        ocp = self._ocp
        steps = self.all_steps()
        if step is None:
            step = self.latest_step()
            if step is None:
                raise CheckpointError(f"no checkpoint found in {self.directory}")
        elif step not in steps:
            raise CheckpointError(f"checkpoint {step} not found in {self.directory} "
                                  f"(available: {steps})")
        where = f"checkpoint {step} in {self.directory}"
        hint = (f"available checkpoints: {steps}; the runner resumes from the newest one that "
                f"restores")
        try:
            meta = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # noqa: BLE001 - any read failure means a damaged checkpoint
            raise CheckpointError(f"{where} is corrupted or incomplete (metadata unreadable: "
                                  f"{type(e).__name__}: {e}); {hint}") from e
        if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
            found = meta.get("format_version") if isinstance(meta, dict) else None
            writer = meta.get("poetjax_version") if isinstance(meta, dict) else None
            raise CheckpointError(f"{where}: incompatible version: format_version {found!r} "
                                  f"(written by poetjax {writer!r}) "
                                  f"is not supported, this poetjax {poetjax.__version__} reads "
                                  f"format_version {FORMAT_VERSION}; {hint}")
        if meta.get("fingerprint") != self.fingerprint:
            raise CheckpointError(f"{where} was written by a different run config (fingerprint "
                                  f"{str(meta.get('fingerprint'))[:12]} != {self.fingerprint[:12]})")
        try:
            saved_meta = self._mngr.item_metadata(step)["state"]
            if saved_meta is None:
                raise ValueError("no array metadata for item 'state'")
            saved = _leaf_specs(saved_meta)
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(f"{where} is corrupted or incomplete (array metadata unreadable: "
                                  f"{type(e).__name__}: {e}); {hint}") from e
        expected = _leaf_specs(template)
        if saved != expected:
            problems = []
            for k in sorted(set(saved) | set(expected)):
                if saved.get(k) != expected.get(k):
                    problems.append(f"{k}: checkpoint {saved.get(k)}, expected {expected.get(k)}")
            raise CheckpointError(f"{where} does not match the expected state layout:\n  "
                                  + "\n  ".join(problems[:20]))
        try:
            restored = self._mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(template)))["state"]
            restored = jax.block_until_ready(restored)
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(f"{where} is corrupted or incomplete ({type(e).__name__}: {e}); "
                                  f"{hint}") from e
        digest = meta.get("digest")
        if digest is not None and state_digest(restored) != digest:
            raise CheckpointError(f"{where} is corrupted: its arrays do not match the SHA-256 digest "
                                  f"saved with it; {hint}")
        return restored

    def restore_newest(self, template):
        """Restore the newest checkpoint that passes every check; returns (state, step, refused).

        ``refused`` lists ``(step, reason)`` for every newer checkpoint that was refused
        (corrupted, truncated, another config, incompatible version or layout). Raises
        ``NoCheckpointError`` if the directory holds no checkpoint, ``CheckpointError`` listing every
        reason if none restores (nothing is changed on disk).
        """
        steps = sorted(self.all_steps(), reverse=True)
        if not steps:
            raise NoCheckpointError(f"no checkpoint found in {self.directory}")
        refused = []
        for step in steps:
            try:
                return self.restore(template, step), int(step), refused
            except CheckpointError as e:
                refused.append((int(step), str(e)))
        lines = "\n".join(f"  checkpoint {s}: {r}" for s, r in refused)
        raise CheckpointError(f"no usable checkpoint in {self.directory}; every one was refused "
                              f"(nothing was changed):\n{lines}")

    def quarantine(self, steps) -> list:
        """Move the step directories ``steps`` into ``run_dir/quarantine/`` (nothing is deleted);
        returns the new paths. Reopens the manager so that these steps are forgotten."""
        moved = []
        self._mngr.close()
        try:
            for step in steps:
                src = self.directory / str(int(step))
                if not src.exists():
                    continue
                dest_dir = self.run_dir.absolute() / QUARANTINE_DIR
                dest_dir.mkdir(parents=True, exist_ok=True)
                dest = dest_dir / f"checkpoint-{int(step)}-{time.strftime('%Y%m%d-%H%M%S')}"
                n = 1
                while dest.exists():
                    n += 1
                    dest = dest_dir / f"checkpoint-{int(step)}-{time.strftime('%Y%m%d-%H%M%S')}-{n}"
                os.replace(src, dest)
                moved.append(dest)
        finally:
            self._open()
        return moved

    def close(self) -> None:
        self._mngr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def restore(run_dir, template_state, step: int | None = None):
    """Restore the latest (or ``step``) checkpoint of a run directory; returns (state, step).

    The fingerprint is taken from ``run_dir/config.json``. See ``Checkpointer.restore`` for errors.
    """
    config = read_config(run_dir)
    ck = Checkpointer(run_dir, fingerprint(config))
    try:
        if step is None:
            step = ck.latest_step()
            if step is None:
                raise CheckpointError(f"no checkpoint found in {ck.directory}")
        return ck.restore(template_state, step), int(step)
    finally:
        ck.close()
