"""Scale-out: sharded GA/POET generations and batched seeds equal the plain program (4 CPU devices
forced in a subprocess so the rest of the suite keeps one device)."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_sharded_and_batched_runs_equal_plain_runs():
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
    assert out["seeds_static_equal"], out
    assert out["seeds_poet_equal"], out


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_over_loopback_equal_one_process():
    """jax.distributed with 2 CPU processes on 127.0.0.1: a globally sharded GA run gives the
    single-process result exactly."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)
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

    from experiments.runner import fake_eval_fn
    from poetjax import ga, terrain

    cfg = ga.GAConfig(pop_size=8)
    gen = ga.make_generation(cfg, fake_eval_fn)
    key = jax.random.PRNGKey(0)
    pop = ga.init(key, cfg)
    for i in range(3):
        pop, _ = gen(jax.random.fold_in(key, i), pop, terrain.make(roughness=1.0))
    assert multi["fitness"] == np.asarray(pop.fitness).tolist()
    assert multi["legs_sum"] == float(np.asarray(pop.legs, np.float64).sum())
