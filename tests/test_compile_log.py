"""poetjax.compile_log / experiments.compiles: the ledger records every XLA build of a process,
compiles and persistent-cache loads told apart, and the table counts them."""

import json
import os
import subprocess
import sys

from experiments import compiles
from poetjax import compile_log

PROGRAM = """
import jax, jax.numpy as jnp
from poetjax import compile_cache
compile_cache.enable()
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # cache even tiny programs
@jax.jit
def heavy(x):
    return jnp.sin(x) * 2.0
heavy(jnp.ones(3)); heavy(jnp.ones(3)); heavy(jnp.ones(5))
"""


def _run(tmp_path, ledger):
    env = dict(os.environ, POETJAX_COMPILE_LOG=str(ledger),
               JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache"))
    subprocess.run([sys.executable, "-c", PROGRAM], env=env, check=True, timeout=300)


def test_ledger_counts_compiles_then_cache_loads(tmp_path):
    ledger = tmp_path / "c.jsonl"
    _run(tmp_path, ledger)  # cold: two shapes -> two compiles (the repeat call builds nothing)
    first = compile_log.read(ledger)
    heavy = [r for r in first if r["program"] == "jit(heavy)"]
    assert len(heavy) == 2 and not any(r["cache_hit"] for r in heavy)
    assert all(r["seconds"] > 0 and r["trace_s"] >= 0 and r["lower_s"] > 0 for r in heavy)
    assert all(r["test"].endswith("::test_ledger_counts_compiles_then_cache_loads") for r in first)
    _run(tmp_path, ledger)  # a second process: both come from the persistent cache
    both = compile_log.read(ledger)
    again = [r for r in both[len(first):] if r["program"] == "jit(heavy)"]
    assert len(again) == 2 and all(r["cache_hit"] for r in again)
    assert len({r["pid"] for r in both}) == 2
    row = next(s for s in compile_log.summarise(both) if s["program"] == "jit(heavy)")
    assert (row["builds"], row["compiles"], row["cache_hits"]) == (4, 2, 2)
    assert row["compile_s"] == sum(r["seconds"] for r in heavy)  # cache loads cost no compile
    totals = compiles.main([str(ledger), "--json", str(tmp_path / "t.json")])
    assert totals["processes"] == 2 and totals["cache_hits"] >= 2 and totals["compiles"] >= 2
    assert json.loads((tmp_path / "t.json").read_text())["totals"] == totals
    by_test = compiles.main([str(ledger), "--by-test"])  # one test built all of them
    assert by_test["programs"] == 1 and by_test["builds"] == totals["builds"]


def test_one_ledger_per_process(tmp_path):
    code = ("from poetjax import compile_log\n"
            f"compile_log.start({str(tmp_path / 'a')!r}); compile_log.start({str(tmp_path / 'a')!r})\n"
            f"compile_log.start({str(tmp_path / 'b')!r})\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "POETJAX_COMPILE_LOG" in r.stderr and "/a'" in r.stderr


def test_recording_collects_the_builds_inside_its_block_only():
    import jax
    import jax.numpy as jnp

    @jax.jit
    def probe(x):
        return jnp.cos(x) + 1.0

    with compile_log.recording() as recs:
        probe(jnp.ones(7)).block_until_ready()
        probe(jnp.ones(7)).block_until_ready()  # the same shape builds nothing more
    inside = [r for r in recs if r["program"] == "jit(probe)"]
    # one build (a compile or a persistent-cache load), traced and lowered first, by this process
    assert len(inside) == 1 and inside[0]["pid"] == os.getpid()
    assert inside[0]["seconds"] > 0 and inside[0]["lower_s"] > 0 and inside[0]["trace_s"] >= 0
    n = len(recs)
    probe(jnp.ones(9)).block_until_ready()  # a new shape after the block: not recorded
    assert len(recs) == n
    with compile_log.recording() as outer:  # two blocks at once each see every build
        with compile_log.recording() as inner:
            probe(jnp.ones(11)).block_until_ready()
        nested = [r["program"] for r in inner]
    assert [r["program"] for r in outer] == nested and "jit(probe)" in nested
