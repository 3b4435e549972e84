"""A run directory: every run file's name, its writer (``RunDir``, one seed's files) and readers.

``config.json`` (``poetjax.checkpoint``: method, run, config, options), ``metrics.jsonl`` (one JSON
object per generation; a record cut by a kill ends it), ``checkpoints/`` (orbax, every
``checkpoint_every`` generations, at generation 0 and at the end), ``lineage.json`` (environment
lineage, rewritten at every checkpoint), ``final_population.npz`` (written when the run ends) and
``morphologies.bin`` (every population's legs and fitness every generation,
``poetjax.analysis.history``); a batch of seeds adds ``seeds.json`` above its run directories.
A resume truncates metrics.jsonl and morphologies.bin back to the restored checkpoint, so the files
equal an uninterrupted run's. Only process 0 writes (``write=False`` elsewhere).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from poetjax import checkpoint
from poetjax.analysis import history as _history
from poetjax.methods import METHODS
from poetjax.run.presets import config_from_saved

CONFIG_FILE = checkpoint.CONFIG_FILE  # "config.json"
CHECKPOINT_DIR = checkpoint.CHECKPOINT_DIR  # "checkpoints"
METRICS_FILE = "metrics.jsonl"
MORPHOLOGIES_FILE = _history.HISTORY_FILE  # "morphologies.bin"
LINEAGE_FILE = "lineage.json"
FINAL_FILE = "final_population.npz"
SEEDS_FILE = "seeds.json"  # marks a batched-seeds directory: {"method", "seeds", "runs"}


# --------------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------------


def _complete_lines(path: Path):
    """(line, record) of metrics.jsonl up to the first unparsable line (a record cut by a kill)."""
    if not path.exists():
        return
    for line in path.read_text().splitlines():
        try:
            yield line, json.loads(line)
        except ValueError:
            return


def read_metrics(run_dir) -> list[dict]:
    """The complete records of ``run_dir/metrics.jsonl`` ([] if it does not exist)."""
    return [rec for _, rec in _complete_lines(Path(run_dir) / METRICS_FILE)]


def count_records(path: Path) -> int:
    """How many complete records metrics.jsonl at ``path`` holds (0 if missing); reads only."""
    return sum(1 for _ in _complete_lines(Path(path)))


def read_config(run_dir) -> dict:
    """config.json of a run directory, as plain JSON (no validation: ``resume.read_saved``)."""
    return json.loads((Path(run_dir) / CONFIG_FILE).read_text())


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


# --------------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------------


def truncate_metrics(path: Path, generation: int) -> int:
    """Keep the complete metrics.jsonl records with generation <= ``generation``; returns how many.

    Stops at the first unparsable line (a record cut by a kill). Rewritten atomically.
    """
    path = Path(path)
    if not path.exists():
        return 0
    kept = [line for line, rec in _complete_lines(path)
            if rec.get("generation", math.inf) <= generation]
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".metrics.", suffix=".tmp")
    os.fchmod(fd, checkpoint.file_mode())  # as a plain open would (mkstemp: 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("".join(line + "\n" for line in kept))
    os.replace(tmp, path)
    return len(kept)


def save_npz_atomic(path: Path, arrays: dict) -> None:
    """``np.savez`` to ``path`` atomically, with a plain ``open``'s permissions."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.npz")
    os.fchmod(fd, checkpoint.file_mode())  # as a plain open would (mkstemp: 0o600)
    os.close(fd)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def prepare_dir(run_dir: Path, resume: bool, ctx: dict) -> None:
    """Check (and for a new run create) the run directory before any work: it must be writable.
    ``ctx["run_dir"]`` records it for the write-failure message."""
    try:
        checkpoint.check_writable(run_dir)
        if (run_dir / CHECKPOINT_DIR).is_dir():
            checkpoint.check_writable(run_dir / CHECKPOINT_DIR)
    except checkpoint.CheckpointSaveError as e:
        raise SystemExit(f"cannot {'resume' if resume else 'start'} the run: {e}") from None
    ctx["run_dir"] = run_dir


def check_new(run_dir: Path) -> None:
    """A new run's directory must not hold a run (config.json, seeds.json or checkpoints)."""
    if (run_dir / CONFIG_FILE).exists() or (run_dir / SEEDS_FILE).exists():
        raise SystemExit(f"{run_dir} already holds a run; use --resume {run_dir} to continue it or "
                         f"choose another --out")
    if committed_steps(run_dir):
        raise SystemExit(f"{run_dir} holds checkpoints but no {CONFIG_FILE}; refusing to mix runs: "
                         f"choose another --out")


def record_of(mod, state, metrics: dict) -> dict:
    """A generation's metrics.jsonl record (without its wall time, ``step_seconds``): the method's
    ``to_json`` and the episodes whose physics went non-finite (contained, ``poetjax.env``)."""
    rec = mod.to_json(state, metrics)
    if "nonfinite" in metrics:
        rec["nonfinite"] = int(metrics["nonfinite"])
    return rec


class RunDir:
    """The files of one run (one seed): config.json, checkpoints, metrics.jsonl, morphologies.bin,
    lineage.json, final_population.npz. ``name_seed``: progress lines name the seed (a batch)."""

    def __init__(self, method: str, run_dir: Path, config: dict, resume: bool, ctx: dict,
                 write: bool = True, name_seed: bool = False):
        self.method, self.mod = method, METHODS[method]
        self.run_dir, self.config, self.resume = Path(run_dir), config, resume
        self.options = config["options"]
        self.cfg = config_from_saved(method, config)
        self.write, self.ctx, self.name_seed = write, ctx, name_seed
        self.metrics_path = self.run_dir / METRICS_FILE
        self.ck, self.mf, self.done = None, None, False

    @property
    def seed(self) -> int:
        return int(self.config["run"]["seed"])

    def _say(self, text: str) -> None:
        print(f"[{self.method}] {text}", flush=True)

    def prepare(self, template) -> None:
        """Check the directory (writable, room for checkpoints) and open the checkpointer; a resume
        of a run killed before its first checkpoint becomes a fresh start."""
        if not self.write:
            return
        prepare_dir(self.run_dir, self.resume, self.ctx)
        if self.resume and not committed_steps(self.run_dir):
            if count_records(self.metrics_path):
                raise SystemExit(f"cannot resume {self.run_dir}: it holds no checkpoint but its "
                                 f"metrics.jsonl has records; refusing to overwrite them")
            self._say(f"{self.run_dir} holds no checkpoint yet: starting it from generation 0")
            self.resume = False
        need = checkpoint.state_nbytes(template) + checkpoint.FREE_SPACE_MARGIN
        free = checkpoint.free_bytes(self.run_dir)
        what = "resume" if self.resume else "start"
        if free < need:
            raise SystemExit(f"cannot {what} the run: {self.run_dir} has {free / 1e6:.1f} MB free, "
                             f"a checkpoint needs about {need / 1e6:.1f} MB")
        keep = int(self.options["keep"])
        if free < (keep + 1) * need:
            self._say(f"warning: {self.run_dir} has {free / 1e6:.1f} MB free, less than "
                      f"{keep + 1} checkpoints of {need / 1e6:.1f} MB")
        self.ck = checkpoint.Checkpointer(self.run_dir, checkpoint.fingerprint(self.config),
                                          max_to_keep=keep, cleanup_tmp=True)
        self.ctx.setdefault("cks", []).append(self.ck)

    def restore_newest(self, template):
        """The newest checkpoint that passes every check (newer refused ones are moved to
        ``quarantine/``, never deleted, and reported), or ``template`` for a fresh start."""
        if not self.resume:
            return template
        try:
            state, step, refused = self.ck.restore_newest(template)
        except checkpoint.CheckpointError as e:
            raise SystemExit(f"cannot resume {self.run_dir}: {e}") from None
        if refused:
            moved = self.ck.quarantine([s for s, _ in refused])
            for (s, why), dest in zip(refused, moved):
                self._say(f"warning: checkpoint {s} refused ({why}); moved to {dest}")
            self._say(f"warning: resuming from the newest good checkpoint, generation {step}")
        return state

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
            self._say(f"resumed {self.run_dir} at generation {gen} "
                      f"({int(self.mod.evaluations(state))} evaluations; {n} metrics records kept)")
        else:
            checkpoint.write_config(self.run_dir, self.config)
            self.metrics_path.write_text("")
            _history.HistoryWriter(self.run_dir, fresh=True).append(state)  # generation 0 bodies
            self.ck.save(0, state)  # last: a run killed before it has no checkpoint, starts over
        self.mf = open(self.metrics_path, "a")

    def record(self, state, metrics, dt: float) -> dict:
        """Append the generation's metrics record and bodies; returns the record."""
        rec = record_of(self.mod, state, metrics)
        rec["step_seconds"] = round(dt, 4)
        if self.write:
            self.mf.write(json.dumps(rec, allow_nan=False) + "\n")
            self.mf.flush()
            _history.HistoryWriter(self.run_dir).append(state)  # morphologies.bin (analysis)
        return rec

    def save(self, state) -> None:
        """Checkpoint ``state`` and rewrite lineage.json."""
        if not self.write:
            return
        gen = int(state.generation)
        self.ck.save(gen, state)
        checkpoint.write_json_atomic(self.run_dir / LINEAGE_FILE, self.mod.lineage(state))
        self._say(f"checkpoint saved: generation {gen}"
                  f"{f' (seed {self.seed})' if self.name_seed else ''}")

    def finish(self, state, reason: str) -> None:
        """Final checkpoint, lineage and final_population.npz."""
        self.done = True
        if not self.write:
            return
        gen = int(state.generation)
        self.ck.save(gen, state)
        checkpoint.write_json_atomic(self.run_dir / LINEAGE_FILE, self.mod.lineage(state))
        save_npz_atomic(self.run_dir / FINAL_FILE, self.mod.final_arrays(state))
        self.close()
        self._say(f"done ({reason}): generation {gen}, {int(self.mod.evaluations(state))} "
                  f"evaluations; results in {self.run_dir}")

    def close(self) -> None:
        if self.mf is not None:
            self.mf.close()
            self.mf = None
        if self.ck is not None:
            self.ck.close()
            self.ck = None
