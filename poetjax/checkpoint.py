"""Checkpoints (orbax) of a run directory's state pytree, for POET / Static / RRI runs.

A run directory holds::

    config.json       the run config (``poetjax.runfiles``: every run file's name and format)
    checkpoints/<g>/  orbax checkpoints of the whole state pytree after g generations (last k kept)
    metrics.jsonl, lineage.json, final_population.npz   the run's records (the run library writes them)

Every checkpoint stores the SHA-256 *fingerprint* of the run's config.json identity (method, run,
config), so a checkpoint can only be restored under the config that wrote it.

Atomicity: checkpoints are saved synchronously by orbax, which writes a step into a temporary
directory and renames it into place when complete; an interrupted save leaves only a temporary
directory, which is ignored (and cleaned up), so the previous checkpoint stays the latest usable
one.

Integrity: every checkpoint's metadata holds a SHA-256 digest of the state's arrays (names, dtypes,
shapes, bytes), checked after restoring, so a bit flip in an array file is caught as well as a
truncated or missing file. ``Checkpointer.restore_newest`` restores the newest checkpoint that
passes every check and reports the refused newer ones; ``quarantine`` moves those out of the way
(into ``run_dir/quarantine/``, never deleting them) so that a resumed run can save its own.

Layout: a checkpoint restores only into a state of the same layout (array names, shapes, dtypes).
A checkpoint of another layout is refused with an error naming the arrays only it has and the
arrays only the expected state has (``LAYOUT_NOTES`` names known earlier layouts). Checkpoints of
POET's 21-field ``POETState`` (commit 0edc97f and earlier, before the archive and lineage became
the ``state.archive`` sub-pytree) are refused this way, not converted: finish such a run with that
version or start a new run.

Disk space and permissions: ``check_writable`` probes a directory before a run starts; ``save``
checks the free space first and turns any failure (``ENOSPC``, ``EACCES``, ...) into a
``CheckpointSaveError`` naming the directory; the previous checkpoints stay intact.
"""

from __future__ import annotations

import hashlib
import os
import tempfile  # noqa: F401 (tests patch checkpoint.tempfile.mkstemp)
import time
from pathlib import Path

import jax
import numpy as np

import poetjax
from poetjax.runfiles import (CHECKPOINT_DIR, FORMAT_VERSION, QUARANTINE_DIR, CheckpointError,
                              CheckpointSaveError, NoCheckpointError, describe_os_error,
                              fingerprint, free_bytes, read_config)

FREE_SPACE_MARGIN = 1 << 20  # bytes of free space kept beyond a checkpoint's size
# an array name that only an earlier state layout has -> what that layout was
LAYOUT_NOTES = {
    "archive_mask": "POET's 21-field POETState of poetjax at commit 0edc97f and earlier, before "
                    "the archive and lineage became the state.archive sub-pytree; this poetjax "
                    "does not convert it: finish that run with that version or start a new run",
}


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


def _layout_mismatch(where: str, saved: dict, expected: dict) -> str:
    """The refusal of a checkpoint whose arrays (``_leaf_specs``) differ from the template's."""
    only_saved = sorted(set(saved) - set(expected))
    only_expected = sorted(set(expected) - set(saved))
    if not (only_saved or only_expected):
        problems = [f"{k}: checkpoint {saved[k]}, expected {expected[k]}"
                    for k in sorted(saved) if saved[k] != expected[k]]
        return (f"{where} does not match the expected state layout:\n  "
                + "\n  ".join(problems[:20]))

    def names(keys):
        return ", ".join(keys[:6]) + (f", ... ({len(keys)} in all)" if len(keys) > 6 else "")

    notes = [note for name, note in LAYOUT_NOTES.items() if name in saved and name not in expected]
    return (f"{where} was written with another state layout: arrays only in the checkpoint: "
            f"{names(only_saved) or 'none'}; only in this poetjax's state: "
            f"{names(only_expected) or 'none'}"
            + "".join(f"; it is {note}" for note in notes))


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
            raise CheckpointError(_layout_mismatch(where, saved, expected))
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
