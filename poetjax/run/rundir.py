"""One run's files over its life: ``RunDir`` writes a run directory (``poetjax.runfiles`` names
and reads them), ``check_new`` / ``prepare_dir`` check it before any work.

A fresh run writes config.json, an empty metrics.jsonl, generation 0's bodies and checkpoint; then
every generation its record and bodies, every ``checkpoint_every`` generations a checkpoint and
lineage.json, and at the end the final checkpoint and final_population.npz. A resume truncates
metrics.jsonl and morphologies.bin back to the restored checkpoint, so the files equal an
uninterrupted run's. Every start and resume appends its line to starts.jsonl (``start_entry``:
which machine ran the generations from there). ``write=False`` writes nothing (another process
than 0, or a run in memory).
"""

from __future__ import annotations

import json
from pathlib import Path

from poetjax import checkpoint, runfiles
from poetjax.analysis import history as _history
from poetjax.run.presets import config_from_saved


def prepare_dir(run_dir: Path, resume: bool, ctx: dict) -> None:
    """Check (and for a new run create) the run directory before any work: it must be writable.
    ``ctx["run_dir"]`` records it for the write-failure message."""
    try:
        runfiles.check_writable(run_dir)
        if (run_dir / runfiles.CHECKPOINT_DIR).is_dir():
            runfiles.check_writable(run_dir / runfiles.CHECKPOINT_DIR)
    except checkpoint.CheckpointSaveError as e:
        raise SystemExit(f"cannot {'resume' if resume else 'start'} the run: {e}") from None
    ctx["run_dir"] = run_dir


def check_new(run_dir: Path) -> None:
    """A new run's directory must not hold a run (config.json, seeds.json or checkpoints)."""
    if (run_dir / runfiles.CONFIG_FILE).exists() or (run_dir / runfiles.SEEDS_FILE).exists():
        raise SystemExit(f"{run_dir} already holds a run; use --resume {run_dir} to continue it or "
                         f"choose another --out")
    if runfiles.committed_steps(run_dir):
        raise SystemExit(f"{run_dir} holds checkpoints but no {runfiles.CONFIG_FILE}; refusing to "
                         f"mix runs: choose another --out")


def record_of(mod, state, metrics: dict) -> dict:
    """A generation's metrics.jsonl record (without its wall time, ``step_seconds``): the method's
    ``to_json`` and the episodes whose physics went non-finite (contained, ``poetjax.env``)."""
    rec = mod.to_json(state, metrics)
    if "nonfinite" in metrics:
        rec["nonfinite"] = int(metrics["nonfinite"])
    return rec


def source() -> dict:
    """The code a run's generations run at: ``code``, the digest of poetjax's source and of the jax /
    jaxlib / brax versions (``programs.code_digest``, 16 hex digits); in a git checkout also its
    ``commit`` and whether poetjax's files differ from it (``dirty``), else both None."""
    import subprocess

    import poetjax
    from poetjax import programs

    root = Path(poetjax.__file__).resolve().parent

    def git(*args):
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                              timeout=10)

    commit = dirty = None
    try:
        head = git("rev-parse", "HEAD")
        if head.returncode == 0:
            commit = head.stdout.strip()
            dirty = bool(git("status", "--porcelain", "--", ".").stdout.strip())
    except (OSError, subprocess.SubprocessError):  # no git, or it hung: the digest still says it
        pass
    return {"code": programs.code_digest()[:16], "commit": commit, "dirty": dirty}


def start_entry(generation: int, resumed: bool) -> dict:
    """A starts.jsonl line: the generation this start continues from, the time (UTC), the
    machine (``runfiles.host``), the code (``source``), jax's versions, backend and
    device and process counts."""
    import datetime

    import jax
    import jaxlib

    return {"generation": int(generation), "resumed": bool(resumed),
            "utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            **runfiles.host(), **source(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "backend": jax.default_backend(), "devices": jax.device_count(),
            "processes": jax.process_count()}


class RunDir:
    """The files of one run (one seed) of method ``mod`` (a ``methods.METHODS`` entry); ``records``
    are this call's metrics records. ``name_seed``: progress lines name the seed (a batch)."""

    def __init__(self, mod, run_dir: Path, config: dict, resume: bool, ctx: dict,
                 write: bool = True, name_seed: bool = False):
        self.mod, self.method = mod, mod.name
        self.run_dir = None if run_dir is None else Path(run_dir)  # None: a run in memory
        self.config, self.resume = config, resume
        self.options = config["options"]
        self.cfg = config_from_saved(mod, config)
        self.write, self.ctx, self.name_seed = write and run_dir is not None, ctx, name_seed
        self.metrics_path = None if run_dir is None else self.run_dir / runfiles.METRICS_FILE
        self.ck, self.done, self.records = None, False, []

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
        if self.resume and not runfiles.committed_steps(self.run_dir):
            if runfiles.count_records(self.metrics_path):
                raise SystemExit(f"cannot resume {self.run_dir}: it holds no checkpoint but its "
                                 f"metrics.jsonl has records; refusing to overwrite them")
            self._say(f"{self.run_dir} holds no checkpoint yet: starting it from generation 0")
            self.resume = False
        need = checkpoint.state_nbytes(template) + checkpoint.FREE_SPACE_MARGIN
        free = runfiles.free_bytes(self.run_dir)
        what = "resume" if self.resume else "start"
        if free < need:
            raise SystemExit(f"cannot {what} the run: {self.run_dir} has {free / 1e6:.1f} MB free, "
                             f"a checkpoint needs about {need / 1e6:.1f} MB")
        keep = int(self.options["keep"])
        if free < (keep + 1) * need:
            self._say(f"warning: {self.run_dir} has {free / 1e6:.1f} MB free, less than "
                      f"{keep + 1} checkpoints of {need / 1e6:.1f} MB")
        self.ck = checkpoint.Checkpointer(self.run_dir, runfiles.fingerprint(self.config),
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
            n = runfiles.truncate_metrics(self.metrics_path, gen)
            _history.truncate(self.run_dir, gen)  # morphologies.bin back to the checkpoint too
            runfiles.write_config(self.run_dir, self.config)
            self._say(f"resumed {self.run_dir} at generation {gen} "
                      f"({int(self.mod.evaluations(state))} evaluations; {n} metrics records kept)")
        else:
            runfiles.write_config(self.run_dir, self.config)
            self.metrics_path.write_text("")
            _history.HistoryWriter(self.run_dir, fresh=True).append(state)  # generation 0 bodies
            self.ck.save(0, state)  # last: a run killed before it has no checkpoint, starts over
        try:  # provenance only: a full disk here costs the line, not the run
            runfiles.append_start(self.run_dir, start_entry(gen, self.resume))
        except OSError as e:
            self._say(f"warning: this start was not recorded in {runfiles.STARTS_FILE}: "
                      f"{runfiles.describe_os_error(e)}")

    def record(self, state, metrics, dt: float) -> dict:
        """Append the generation's metrics record and bodies; returns the record."""
        rec = record_of(self.mod, state, metrics)
        rec["step_seconds"] = round(dt, 4)
        self.records.append(rec)
        if self.write:
            # opened per record, as morphologies.bin: a file replaced under a running run (a
            # checkout, a stash and its pop) takes the next record instead of an unlinked copy
            with open(self.metrics_path, "a") as f:
                f.write(json.dumps(rec, allow_nan=False) + "\n")
            _history.HistoryWriter(self.run_dir).append(state)  # morphologies.bin (analysis)
        return rec

    def save(self, state) -> None:
        """Checkpoint ``state`` and rewrite lineage.json."""
        if not self.write:
            return
        gen = int(state.generation)
        self.ck.save(gen, state)
        runfiles.write_json_atomic(self.run_dir / runfiles.LINEAGE_FILE, self.mod.lineage(state))
        self._say(f"checkpoint saved: generation {gen}"
                  f"{f' (seed {self.seed})' if self.name_seed else ''}")

    def finish(self, state, reason: str) -> None:
        """Final checkpoint, lineage and final_population.npz."""
        self.done = True
        if not self.write:
            return
        gen = int(state.generation)
        self.ck.save(gen, state)
        runfiles.write_json_atomic(self.run_dir / runfiles.LINEAGE_FILE, self.mod.lineage(state))
        runfiles.save_npz_atomic(self.run_dir / runfiles.FINAL_FILE, self.mod.final_arrays(state))
        self.close()
        self._say(f"done ({reason}): generation {gen}, {int(self.mod.evaluations(state))} "
                  f"evaluations; results in {self.run_dir}")

    def close(self) -> None:
        if self.ck is not None:
            self.ck.close()
            self.ck = None
