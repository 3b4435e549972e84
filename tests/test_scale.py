"""Scale-out: sharded GA/POET generations and batched seeds equal the plain program (4 CPU devices
forced in a subprocess so the rest of the suite keeps one device)."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest
from runhelpers import assert_same_files, records, subprocess_env, xla_flags

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_sharded_and_batched_runs_equal_plain_runs():
    # XLA's default flags (not the suite's, ``xla_flags``): this checks vmapped POET seeds equal
    # each seed alone bit for bit (stand-in evaluation), which holds under the default fusion
    # emitters only (without them they differ in the last bits; docs/scaling.md promises vmap
    # only to round-off)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               PYTHONPATH=str(ROOT))
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".jax_cache"))
    res = subprocess.run([sys.executable, str(ROOT / "tests" / "_sharded_check.py")], env=env,
                         capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4
    assert out["ga_sharded"] == 4  # the population really is spread over 4 devices
    assert out["ga_equal"], out
    assert out["poet_equal"], out
    for name in ("static", "poet"):
        for mode in ("map", "vmap"):
            assert out[f"seeds_{name}_{mode}_equal"], (name, mode, out)
    assert out["runner_shard_equal"], out


@pytest.mark.slow
@pytest.mark.optimized  # bit-identity of two programs: holds for optimised code
def test_batched_seeds_with_the_physics_equal_each_seed_alone():
    """With the real physics, ``seeds.step`` in its default ``map`` mode gives every seed the bits
    of its lone run (``vmap`` would change the physics' batch size, hence XLA's code and the
    round-off). Static curriculum, P = 8, 4 rollouts of 10 steps, 2 generations."""
    import jax
    import numpy as np

    from poetjax.run.presets import build_config
    from poetjax import curricula, seeds
    from poetjax.evaluate import make_eval_fn

    cfg = build_config("static", "smoke")
    ev = make_eval_fn(rollouts=cfg.ga.rollouts, max_steps=10)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    batch = seeds.init(curricula.Static, keys, cfg)
    alone = [curricula.Static.init(k, cfg) for k in keys]
    for _ in range(2):
        batch, _ = seeds.step(curricula.Static, batch, cfg, ev)
        alone = [curricula.Static.step(s, cfg, ev)[0] for s in alone]
    for i in range(2):
        got = seeds.unstack(batch, i)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(alone[i])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(alone[0].pop.fitness), np.asarray(alone[1].pop.fitness))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.optimized  # bit-identity of two programs: holds for optimised code
def test_two_processes_over_loopback_equal_one_process():
    """jax.distributed with 2 CPU processes on 127.0.0.1: a globally sharded GA run gives the
    single-process result exactly."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env["XLA_FLAGS"] = xla_flags()  # the suite's flags without a device count
    port = _free_port()
    script = str(ROOT / "tests" / "_distributed_check.py")
    procs = [subprocess.Popen([sys.executable, script, str(i), str(port)], env=env, cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    try:
        outs = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    multi = json.loads(outs[0][0].strip().splitlines()[-1])
    assert multi["processes"] == 2 and multi["devices"] == 2

    import jax
    import numpy as np

    from poetjax.stand_in import fake_eval_fn
    from poetjax import ga, terrain

    cfg = ga.GAConfig(pop_size=8)
    gen = ga.make_generation(cfg, fake_eval_fn)
    key = jax.random.PRNGKey(0)
    pop = ga.init(key, cfg)
    for i in range(3):
        pop, _ = gen(jax.random.fold_in(key, i), pop, terrain.make(roughness=1.0))
    assert multi["fitness"] == np.asarray(pop.fitness).tolist()
    assert multi["legs_sum"] == float(np.asarray(pop.legs, np.float64).sum())


# --------------------------------------------------------------------------------------------------
# The runner's scale-out flags: --seeds (one program, one run directory per seed), --shard and
# jax.distributed processes; fake evaluation so that each run takes seconds.
# --------------------------------------------------------------------------------------------------


SMOKE = ["--preset", "smoke", "--evaluation", "stand-in", "--budget", "1200"]  # seeds 0 and 1 end at 14 and 13


@pytest.mark.slow
@pytest.mark.optimized  # bit-identity of two programs: holds for optimised code
def test_runner_seeds_batches_and_resumes_like_lone_runs(tmp_path, tmp_path_factory):
    """``--seeds`` runs (batch == each seed alone, seeds ending at different generations; a batched
    resume after a damaged newest checkpoint; one seed of a batch resumed alone), driven by
    ``tests/_seeds_check.py`` in a fresh process: in this long-lived pytest process jaxlib has
    crashed (SIGSEGV / abort) loading the lax.map program from the persistent compilation cache,
    which a fresh process, as a user's run is, does not do."""
    env = subprocess_env(tmp_path_factory)
    env["XLA_FLAGS"] = xla_flags()  # the suite's flags without a device count
    res = subprocess.run([sys.executable, str(ROOT / "tests" / "_seeds_check.py"), str(tmp_path)],
                         env=env, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, (res.stdout[-3000:], res.stderr[-5000:])
    assert res.stdout.strip().splitlines()[-1] == "seeds checks passed"


def test_runner_seeds_flags_are_validated(tmp_path):
    from poetjax.run import train

    for bad in ("", "a", "3-1", "1,1", "-1"):
        with pytest.raises(SystemExit, match="--seeds"):
            train.main("poet", SMOKE + ["--seeds", bad, "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="--seed = 3 is invalid: must be omitted with --seeds"):
        train.main("poet", SMOKE + ["--seeds", "0-1", "--seed", "3", "--out", str(tmp_path / "y")])
    with pytest.raises(SystemExit, match="--num-processes, --process-id missing"):
        train.main("poet", SMOKE + ["--coordinator", "127.0.0.1:1", "--out", str(tmp_path / "z")])
    with pytest.raises(SystemExit, match="--process-id = 2 is invalid: must be an int in"):
        train.main("poet", SMOKE + ["--coordinator", "127.0.0.1:1", "--num-processes", "2",
                                     "--process-id", "2"])
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def _runner_cmd(*flags):
    return [sys.executable, "-m", "experiments.poet", *SMOKE, *flags]


@pytest.mark.slow
@pytest.mark.optimized  # bit-identity of the sharded step's pieces and the stored programs
def test_runner_two_processes_write_once_and_equal_one_process(tmp_path, tmp_path_factory):
    """Two jax.distributed CPU processes over loopback run one POET run (individuals split across
    them): process 0 alone writes the run directory, which equals the single-process run; the
    2-process run resumes from its checkpoint the same way."""
    env = subprocess_env(tmp_path_factory)
    env["XLA_FLAGS"] = xla_flags()  # the suite's flags without a device count
    run = tmp_path / "run"

    def two(*flags):
        port = _free_port()
        procs = [subprocess.Popen(_runner_cmd("--coordinator", f"127.0.0.1:{port}",
                                              "--num-processes", "2", "--process-id", str(i),
                                              *flags),
                                  env=env, cwd=ROOT, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True) for i in range(2)]
        try:
            outs = [p.communicate(timeout=300)[0] for p in procs]
        finally:
            for p in procs:
                p.kill()
        assert all(p.returncode == 0 for p in procs), [o[-3000:] for o in outs]
        return outs

    outs = two("--seed", "1", "--out", str(run), "--generations", "7")
    assert "2 process(es)" in outs[0] and "checkpoint saved: generation 6" in outs[0]
    assert "checkpoint saved" not in outs[1]  # only process 0 writes
    two("--resume", str(run), "--generations", "1000")
    ref = tmp_path / "ref"
    one = subprocess.run(_runner_cmd("--seed", "1", "--out", str(ref)), env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-3000:]
    assert_same_files(run, ref)
    assert (ref / "morphologies.bin").exists()
