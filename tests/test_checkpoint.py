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

from poetjax import checkpoint, curricula, ga, poet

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
    conf = checkpoint.make_run_config("poet", {"seed": 1, "preset": "smoke"}, CFG,
                                      {"generations": 10})
    checkpoint.write_config(tmp_path, conf)
    saved = checkpoint.read_config(tmp_path)
    assert saved["format_version"] == checkpoint.FORMAT_VERSION
    assert checkpoint.config_from_dict(poet.POETConfig, saved["config"]) == CFG
    # options (e.g. the generation limit) may differ; identity fields may not
    checkpoint.check_config(tmp_path, dict(conf, options={"generations": 99}))
    other = checkpoint.make_run_config(
        "poet", {"seed": 2, "preset": "smoke"},
        dataclasses.replace(CFG, ga=ga.GAConfig(pop_size=16)), {})
    with pytest.raises(checkpoint.ConfigMismatchError) as e:
        checkpoint.check_config(tmp_path, other)
    msg = str(e.value)
    assert "config.ga.pop_size" in msg and "run.seed" in msg and "saved 8, requested 16" in msg
    assert checkpoint.config_from_dict(curricula.RRIConfig, checkpoint.config_to_dict(
        curricula.RRIConfig(ga=GCFG))) == curricula.RRIConfig(ga=GCFG)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(checkpoint.CheckpointError, match="corrupted"):
        checkpoint.read_config(tmp_path)


# --------------------------------------------------------------------------------------------------
# The runner: kill after a checkpoint, resume, compare with an uninterrupted run.
# --------------------------------------------------------------------------------------------------


def _env(tmp_path_factory):
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "jax_cache"))
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def _cmd(*args):
    return [sys.executable, "-m", "experiments.poet", "--preset", "smoke", "--fake-eval",
            "--generations", "12", "--checkpoint-every", "3", *args]


def _records(run_dir):
    recs = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for r in recs:
        r.pop("step_seconds")
    return recs


def test_kill_and_resume_is_bit_identical(tmp_path, tmp_path_factory):
    from experiments import runner

    env = _env(tmp_path_factory)
    ref, run = tmp_path / "ref", tmp_path / "run"
    runner.main("poet", _cmd("--out", str(ref))[3:])  # the uninterrupted reference, in-process

    proc = subprocess.Popen(_cmd("--out", str(run), "--step-delay", "0.2"), cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in proc.stdout:
            if "checkpoint saved: generation 6" in line:
                proc.send_signal(signal.SIGKILL)
                break
    finally:
        proc.kill()
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    n_before = len((run / "metrics.jsonl").read_text().splitlines())
    assert 6 <= n_before < 12

    # resuming with a different identity flag is refused, naming the field; so is starting a new
    # run in an existing run directory
    with pytest.raises(SystemExit, match=r"run\.seed: saved 0, requested 5"):
        runner.main("poet", ["--resume", str(run), "--seed", "5"])
    with pytest.raises(SystemExit, match="--resume"):
        runner.main("poet", _cmd("--out", str(run))[3:])

    out = subprocess.run([sys.executable, "-m", "experiments.poet", "--resume", str(run)],
                         cwd=ROOT, env=env, check=True, capture_output=True, text=True, timeout=300)
    assert "resumed" in out.stdout

    assert _records(run) == _records(ref)
    assert [r["generation"] for r in _records(run)] == list(range(1, 13))
    assert json.loads((run / "lineage.json").read_text()) == json.loads(
        (ref / "lineage.json").read_text())
    a, b = np.load(run / "final_population.npz"), np.load(ref / "final_population.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k])
    saved = checkpoint.read_config(run)
    cfg = checkpoint.config_from_dict(poet.POETConfig, saved["config"])
    template = poet.init(jax.random.PRNGKey(0), cfg)
    s_run, g_run = checkpoint.restore(run, template)
    s_ref, g_ref = checkpoint.restore(ref, template)
    assert g_run == g_ref == 12
    _assert_equal(s_run, s_ref)
    assert int(s_run.archive_count) > 1  # environments were created during the run
