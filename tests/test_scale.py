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
