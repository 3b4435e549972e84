"""Checkpoints (orbax) and run directories: round trip, retention, refusal of mismatches,
corruption, interrupted saves, and a killed-and-resumed runner run that is bit-identical to an
uninterrupted one."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import checkpoint, curricula, ga, poet, runfiles
from runhelpers import assert_same_files, kill_at, records, restored_pair, subprocess_env

ROOT = Path(__file__).resolve().parents[1]
GCFG = ga.GAConfig(pop_size=8)
CFG = poet.POETConfig(max_pairs=3, num_children=4, archive_capacity=16, ga=GCFG)
FP = "0" * 64


def _state():
    st = poet.init(jax.random.PRNGKey(3), CFG)
    return st.replace(generation=jnp.int32(7), score=st.score.at[0].set(123.5),
                      evals_train=jnp.int32(4242))


def _assert_equal(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_and_retention(tmp_path):
    st = _state()
    with checkpoint.Checkpointer(tmp_path, FP, max_to_keep=2) as ck:
        for g in range(4):
            ck.save(g, st.replace(generation=jnp.int32(g)))
        assert ck.all_steps() == [2, 3] and ck.latest_step() == 3
        back = ck.restore(st)
        _assert_equal(back, st.replace(generation=jnp.int32(3)))
        assert isinstance(back, poet.POETState)
        _assert_equal(ck.restore(st, step=2), st.replace(generation=jnp.int32(2)))
    # a different state type round-trips too
    cfg = curricula.RRIConfig(ga=GCFG)
    rri = curricula.RRI.init(jax.random.PRNGKey(0), cfg)
    with checkpoint.Checkpointer(tmp_path / "rri", FP) as ck:
        ck.save(0, rri)
        _assert_equal(ck.restore(rri), rri)


def test_refuses_other_fingerprint_and_layout(tmp_path):
    st = _state()
    with checkpoint.Checkpointer(tmp_path, FP) as ck:
        ck.save(1, st)
    with checkpoint.Checkpointer(tmp_path, "1" * 64) as ck:
        with pytest.raises(checkpoint.CheckpointError, match="different run config"):
            ck.restore(st)
    other = poet.init(jax.random.PRNGKey(0), dataclasses.replace(CFG, max_pairs=4))
    with checkpoint.Checkpointer(tmp_path, FP) as ck:
        with pytest.raises(checkpoint.CheckpointError, match=r"pop\.weights"):
            ck.restore(other)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # orbax teardown
def test_corrupted_checkpoint_is_reported(tmp_path):
    st = _state()
    with checkpoint.Checkpointer(tmp_path, FP) as ck:
        ck.save(1, st)
        ck.save(2, st)
    step_dir = tmp_path / "checkpoints" / "2" / "state"
    for f in step_dir.rglob("*"):
        if f.is_file() and "ocdbt" in str(f.relative_to(step_dir)) or f.parent.name == "d":
            f.write_bytes(b"garbage")
    with checkpoint.Checkpointer(tmp_path, FP) as ck:
        with pytest.raises(checkpoint.CheckpointError, match=r"checkpoint 2 .*corrupted"):
            ck.restore(st)
        _assert_equal(ck.restore(st, step=1), st)  # the previous one is still usable


def test_interrupted_save_leaves_previous_checkpoint(tmp_path):
    st = _state()
    with checkpoint.Checkpointer(tmp_path, FP) as ck:
        ck.save(5, st)
    # what a kill during orbax's save leaves behind: an unfinished temporary step directory
    tmp = tmp_path / "checkpoints" / "6.orbax-checkpoint-tmp-1234567"
    (tmp / "state").mkdir(parents=True)
    (tmp / "state" / "partial").write_bytes(b"\0" * 10)
    with checkpoint.Checkpointer(tmp_path, FP) as ck:
        assert ck.latest_step() == 5
        _assert_equal(ck.restore(st), st)


def test_config_json_and_mismatch_names_field(tmp_path):
    conf = runfiles.make_run_config("poet", {"seed": 1, "preset": "smoke"}, CFG,
                                      {"generations": 10})
    runfiles.write_config(tmp_path, conf)
    saved = runfiles.read_config(tmp_path)
    assert saved["format_version"] == checkpoint.FORMAT_VERSION
    assert runfiles.config_from_dict(poet.POETConfig, saved["config"]) == CFG
    # options (e.g. the generation limit) may differ; identity fields may not
    runfiles.check_config(tmp_path, dict(conf, options={"generations": 99}))
    other = runfiles.make_run_config(
        "poet", {"seed": 2, "preset": "smoke"},
        dataclasses.replace(CFG, ga=ga.GAConfig(pop_size=16)), {})
    with pytest.raises(runfiles.ConfigMismatchError) as e:
        runfiles.check_config(tmp_path, other)
    msg = str(e.value)
    assert "config.ga.pop_size" in msg and "run.seed" in msg and "saved 8, requested 16" in msg
    assert runfiles.config_from_dict(curricula.RRIConfig, runfiles.config_to_dict(
        curricula.RRIConfig(ga=GCFG))) == curricula.RRIConfig(ga=GCFG)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(checkpoint.CheckpointError, match="corrupted"):
        runfiles.read_config(tmp_path)


# --------------------------------------------------------------------------------------------------
# The runner: kill after a checkpoint, resume, compare with an uninterrupted run.
# --------------------------------------------------------------------------------------------------


def _cmd(*args):
    return [sys.executable, "-m", "experiments.poet", "--preset", "smoke", "--evaluation", "stand-in",
            "--generations", "12", "--checkpoint-every", "3", *args]


def _flags(*args):
    """``_cmd``'s run flags (for the in-process ``poetjax.run.train.main``); later flags override."""
    return _cmd(*args)[3:]


@pytest.mark.slow
def test_kill_and_resume_is_bit_identical(tmp_path, tmp_path_factory, reference):
    from poetjax.run import train

    env = subprocess_env(tmp_path_factory)
    ref, run = reference, tmp_path / "run"  # the uninterrupted reference: an in-process run

    rc = kill_at(_cmd("--out", str(run), "--step-delay", "0.2"), "checkpoint saved: generation 6",
                 env)
    assert rc == -signal.SIGKILL
    n_before = len((run / "metrics.jsonl").read_text().splitlines())
    assert 6 <= n_before < 12

    # resuming with a different identity flag is refused, naming the field; so is starting a new
    # run in an existing run directory
    with pytest.raises(SystemExit, match=r"run\.seed: saved 0, requested 5"):
        train.main("poet", ["--resume", str(run), "--seed", "5"])
    with pytest.raises(SystemExit, match="--resume"):
        train.main("poet", _flags("--out", str(run)))

    out = subprocess.run([sys.executable, "-m", "experiments.poet", "--resume", str(run)],
                         cwd=ROOT, env=env, check=True, capture_output=True, text=True, timeout=300)
    assert "resumed" in out.stdout

    _assert_same_run(run, ref)
    s_run, _ = restored_pair(run, ref, 12)
    assert int(s_run.archive.count) > 1  # environments were created during the run


# --------------------------------------------------------------------------------------------------
# Reliability (README "Guarantees"): damaged checkpoints are refused and the newest good one is used; random
# kills (also during saves) always leave a resumable directory; disk-full / read-only directories
# stop a run with a clear message and lose nothing saved before.
# --------------------------------------------------------------------------------------------------

import errno  # noqa: E402
import random  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402

GENS = 12


def _data_files(run_dir_or_ck, step):
    d = Path(run_dir_or_ck) / "checkpoints" / str(step) / "state"
    return sorted((f for f in d.rglob("*") if f.is_file() and f.parent.name == "d"),
                  key=lambda f: f.stat().st_size)


def _truncate(step_dir_root, step):
    for f in _data_files(step_dir_root, step):
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def _flip_byte(step_dir_root, step):
    f = _data_files(step_dir_root, step)[-1]  # the largest array file
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0xFF
    f.write_bytes(bytes(b))


def _set_meta(step_dir_root, step, **kv):
    f = Path(step_dir_root) / "checkpoints" / str(step) / "meta" / "metadata"
    meta = json.loads(f.read_text())
    meta.update(kv)
    f.write_text(json.dumps(meta))


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", ["truncated", "bit_flip", "version", "other_config",
                                    "missing_state"])
def test_damaged_checkpoint_refused_and_newest_good_used(tmp_path, damage):
    st = _state()
    with checkpoint.Checkpointer(tmp_path, FP) as ck:
        ck.save(1, st.replace(generation=jnp.int32(1)))
        ck.save(2, st)
    if damage == "truncated":
        _truncate(tmp_path, 2)
        match = "corrupted"
    elif damage == "bit_flip":
        _flip_byte(tmp_path, 2)
        match = "corrupted"
    elif damage == "version":
        _set_meta(tmp_path, 2, format_version=99)
        match = "incompatible version: format_version 99"
    elif damage == "other_config":
        _set_meta(tmp_path, 2, fingerprint="f" * 64)
        match = "different run config"
    else:
        shutil.rmtree(tmp_path / "checkpoints" / "2" / "state")
        match = "corrupted or incomplete"
    with checkpoint.Checkpointer(tmp_path, FP) as ck:
        with pytest.raises(checkpoint.CheckpointError, match=match):
            ck.restore(st, step=2)
        back, step, refused = ck.restore_newest(st)
        assert step == 1 and [s for s, _ in refused] == [2] and match.split(":")[0] in refused[0][1]
        _assert_equal(back, st.replace(generation=jnp.int32(1)))
        moved = ck.quarantine([2])
        assert ck.all_steps() == [1] and moved[0].parent == tmp_path / "quarantine"
        assert moved[0].is_dir()  # kept, never deleted
        ck.save(2, st)  # the resumed run can write its own checkpoint 2
        _assert_equal(ck.restore(st), st)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_no_usable_checkpoint_is_refused_and_nothing_changes(tmp_path):
    st = _state()
    with checkpoint.Checkpointer(tmp_path, FP) as ck:
        with pytest.raises(checkpoint.NoCheckpointError):
            ck.restore_newest(st)
        ck.save(1, st)
        ck.save(2, st)
    _truncate(tmp_path, 1)
    _set_meta(tmp_path, 2, format_version=0)
    before = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    with checkpoint.Checkpointer(tmp_path, FP) as ck:
        with pytest.raises(checkpoint.CheckpointError, match=r"no usable checkpoint(.|\n)*"
                                                             r"checkpoint 2: (.|\n)*checkpoint 1"):
            ck.restore_newest(st)
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == before


# ---- the runner ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted in-process run: 12 generations, fake evaluation."""
    from poetjax.run import train

    ref = tmp_path_factory.mktemp("reference") / "ref"
    train.main("poet", _flags("--out", str(ref)))
    return ref


def _assert_same_run(run, ref):
    assert_same_files(run, ref)
    assert [r["generation"] for r in records(run)] == list(range(1, GENS + 1))
    cfg = runfiles.config_from_dict(poet.POETConfig, runfiles.read_config(run)["config"])
    template = poet.init(jax.random.PRNGKey(0), cfg)
    s_run, g_run = checkpoint.restore(run, template)
    s_ref, g_ref = checkpoint.restore(ref, template)
    assert g_run == g_ref == GENS
    _assert_equal(s_run, s_ref)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_runner_falls_back_to_newest_good_checkpoint(tmp_path, reference, capsys):
    from poetjax.run import train

    run = tmp_path / "run"
    train.main("poet", _flags("--generations", "9", "--out", str(run)))
    assert runfiles.committed_steps(run) == [3, 6, 9]
    _truncate(run, 9)
    _set_meta(run, 6, fingerprint="0" * 64)  # "from another config"
    capsys.readouterr()
    train.main("poet", ["--resume", str(run), "--generations", str(GENS)])
    out = capsys.readouterr().out
    assert "checkpoint 9 refused" in out and "checkpoint 6 refused" in out
    assert "newest good checkpoint, generation 3" in out and "resumed" in out
    assert sorted(p.name.split("-")[1] for p in (run / "quarantine").iterdir()) == ["6", "9"]
    _assert_same_run(run, reference)


def test_runner_resumes_a_run_killed_before_its_first_checkpoint(tmp_path, reference):
    from poetjax.run import train

    run = tmp_path / "run"
    train.main("poet", _flags("--out", str(run), "--generations", "0"))
    shutil.rmtree(run / "checkpoints")  # as if killed between config.json and checkpoint 0
    (run / "metrics.jsonl").write_text("")
    train.main("poet", ["--resume", str(run), "--generations", str(GENS)])
    _assert_same_run(run, reference)
    # but a run with records and no checkpoint is never overwritten
    shutil.rmtree(run / "checkpoints")
    with pytest.raises(SystemExit, match="no checkpoint but its metrics.jsonl has records"):
        train.main("poet", ["--resume", str(run)])


def _proc(cmd, env):
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, bufsize=1)


@pytest.mark.slow
def test_random_kills_then_resume_are_bit_identical(tmp_path, tmp_path_factory, reference):
    """SIGKILL a runner subprocess 4 times at random points (seeded): right after it announces a
    checkpoint save (so mid-save) or a random delay into a generation; resume after each kill. The
    final run equals the uninterrupted reference bit for bit; no checkpoint is ever damaged."""
    env = subprocess_env(tmp_path_factory)
    rng = random.Random(7)
    run = tmp_path / "run"
    first = _cmd("--out", str(run), "--checkpoint-every", "1", "--step-delay", "0.02")
    resume = [sys.executable, "-m", "experiments.poet", "--resume", str(run), "--step-delay", "0.02"]
    log = []
    for i in range(4):
        mode = "save" if i % 2 == 0 else "time"
        nth = rng.randint(1, 3)
        delay = rng.uniform(0.0, 0.4)
        proc = _proc(first if i == 0 else resume, env)
        seen = 0
        try:
            for line in proc.stdout:
                if mode == "save" and "checkpoint saving" in line:
                    seen += 1
                    if seen == nth:
                        proc.send_signal(signal.SIGKILL)
                        break
                if mode == "time" and "| evals" in line:
                    time.sleep(delay)
                    proc.send_signal(signal.SIGKILL)
                    break
        finally:
            proc.kill()
            proc.wait(timeout=60)
        tmp_dirs = [p.name for p in (run / "checkpoints").glob("*.orbax-checkpoint-tmp*")]
        log.append((mode, nth if mode == "save" else round(delay, 3), proc.returncode,
                    runner_steps(run), tmp_dirs))
    out = subprocess.run(resume, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "resumed" in out.stdout
    assert not (run / "quarantine").exists(), log  # no committed checkpoint was ever damaged
    assert not list((run / "checkpoints").glob("*tmp*"))  # interrupted saves were cleaned up
    assert all(rc == -signal.SIGKILL for _, _, rc, _, _ in log), log
    _assert_same_run(run, reference)
    assert all(r["nonfinite"] == 0 for r in records(run))  # counted every generation
    print(log)


def runner_steps(run):
    from poetjax import runfiles

    return runfiles.committed_steps(run)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_disk_full_during_save_stops_cleanly_and_loses_nothing(tmp_path, reference, monkeypatch):
    import orbax.checkpoint as ocp

    from poetjax.run import train

    run = tmp_path / "run"
    real_save = ocp.CheckpointManager.save

    def full_disk(self, step, *a, **kw):
        if step == 6:  # what a full disk leaves: a partial temporary step directory, then ENOSPC
            partial = Path(self.directory) / "6.orbax-checkpoint-tmp-42" / "state"
            partial.mkdir(parents=True)
            (partial / "chunk").write_bytes(b"\0" * 100)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(partial / "chunk"))
        return real_save(self, step, *a, **kw)

    monkeypatch.setattr(ocp.CheckpointManager, "save", full_disk)
    with pytest.raises(SystemExit) as e:
        train.main("poet", _flags("--out", str(run)))
    msg = str(e.value)
    assert "No space left on device" in msg and "ENOSPC" in msg and str(run / "checkpoints") in msg
    assert "latest complete checkpoint is generation 3" in msg and f"--resume {run}" in msg
    monkeypatch.undo()
    assert runfiles.committed_steps(run) == [0, 3]
    train.main("poet", ["--resume", str(run)])  # space freed: the run continues, nothing lost
    _assert_same_run(run, reference)
    assert not list((run / "checkpoints").glob("*tmp*"))  # the partial save was cleaned up


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_not_enough_free_space_is_refused_before_writing(tmp_path, monkeypatch):
    from poetjax.run import train

    st = _state()
    with checkpoint.Checkpointer(tmp_path / "ck", FP) as ck:
        ck.save(1, st)
        monkeypatch.setattr(checkpoint, "free_bytes", lambda d: 1000)
        with pytest.raises(checkpoint.CheckpointSaveError, match=r"not enough free space "
                                                                 r"\(0\.0 MB free"):
            ck.save(2, st)
        assert ck.all_steps() == [1]
    with checkpoint.Checkpointer(tmp_path / "ck", FP) as ck:
        _assert_equal(ck.restore(st), st)
    monkeypatch.setattr(runfiles, "free_bytes", lambda d: 1000)  # the run's check before any work
    with pytest.raises(SystemExit, match="MB free, a checkpoint needs about"):
        train.main("poet", _flags("--out", str(tmp_path / "run")))
    assert not (tmp_path / "run" / "config.json").exists()


def _deny_writes_under(monkeypatch, root):
    """chmod alone does not stop root: also make probe files under ``root`` fail with EACCES."""
    real = checkpoint.tempfile.mkstemp

    def mkstemp(*a, dir=None, **kw):
        if dir is not None and Path(dir).absolute().is_relative_to(Path(root).absolute()):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(dir))
        return real(*a, dir=dir, **kw)

    monkeypatch.setattr(checkpoint.tempfile, "mkstemp", mkstemp)


def test_read_only_run_directory_is_refused_before_any_work(tmp_path, monkeypatch):
    from poetjax.run import train

    run = tmp_path / "run"
    train.main("poet", _flags("--generations", "3", "--out", str(run)))
    snapshot = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    os.chmod(run, 0o555)
    try:
        _deny_writes_under(monkeypatch, run)
        with pytest.raises(SystemExit, match=rf"cannot resume the run: {run} is not writable "
                                             r"\(PermissionError EACCES"):
            train.main("poet", ["--resume", str(run), "--generations", "6"])
        with pytest.raises(SystemExit, match="cannot start the run: .* is not writable"):
            train.main("poet", _flags("--out", str(run / "sub")))
    finally:
        os.chmod(run, 0o755)
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == snapshot


def test_disk_full_on_other_run_files_names_the_path(tmp_path, reference, monkeypatch):
    from poetjax.run import train

    run = tmp_path / "run"
    real = runfiles.write_json_atomic

    def full(path, obj):
        if Path(path).name == "lineage.json":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, obj)

    monkeypatch.setattr(runfiles, "write_json_atomic", full)
    with pytest.raises(SystemExit) as e:
        train.main("poet", _flags("--out", str(run)))
    msg = str(e.value)
    assert f"OSError ENOSPC: No space left on device ({run / 'lineage.json'})" in msg
    assert "latest complete checkpoint is generation 3" in msg  # saved just before lineage.json
    monkeypatch.undo()
    train.main("poet", ["--resume", str(run)])
    _assert_same_run(run, reference)
