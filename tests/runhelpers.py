"""Helpers shared by the tests that drive the run programs in subprocesses (kill / resume tests)."""

from __future__ import annotations

import json
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# XLA:CPU flags of every test process (tests/conftest.py sets them before jax starts; subprocesses
# inherit them or get them from ``xla_flags``). The suite is compile-bound: without the fusion
# emitters XLA compiles a physics program ≈ 30 % faster, with the same ops and float32 results that
# differ from the default's only in the last bits (docs/design.md, Performance notes). Runs keep
# XLA's defaults; a flag already in XLA_FLAGS is left as it is.
TEST_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
# ... and XLA at -O0 (jax's ``jax_disable_most_optimizations``, set from this variable before jax
# starts): most tests run their programs for seconds after compiling them for tens of seconds, and
# a physics program compiles ≈ 2x faster at -O0 but runs ≈ 3x slower. Tests marked ``optimized``
# (conftest) compile with XLA's default, as runs always do: they run long, or check that two
# programs agree bit for bit, which -O0 code does not keep.
LESS_OPTIMISED = "JAX_DISABLE_MOST_OPTIMIZATIONS"


def es_walker_weights():
    """The committed ES walker's weights (2720,) float32 (docs/learning/walker.npz, default
    body): a gait that walks in gymnasium's Box2D and in poetjax."""
    import numpy as np

    with np.load(ROOT / "docs" / "learning" / "walker.npz") as d:
        return np.asarray(d["weights"], np.float32)


def xla_flags(*extra: str, base: str = "") -> str:
    """``base`` (an XLA_FLAGS value) with ``TEST_XLA_FLAGS`` (each unless ``base`` sets that flag)
    and ``extra`` added."""
    have = {f.split("=")[0] for f in base.split()}
    add = [f for f in TEST_XLA_FLAGS if f.split("=")[0] not in have]
    return " ".join([base, *add, *extra]).strip()


def subprocess_env(tmp_path_factory) -> dict:
    """Environment for a runner subprocess: the repository importable, CPU, a compilation cache."""
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "jax_cache"))
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.setdefault("POETJAX_DEVICES", "1")  # the suite's one-device programs; tests of the
    return env  # device split set their own count


def records(run_dir) -> list[dict]:
    """metrics.jsonl of a run without its wall-clock field (which differs between runs)."""
    recs = [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]
    for r in recs:
        r.pop("step_seconds")
    return recs


def assert_same_files(run, ref) -> None:
    """Two run directories hold the same run: metrics records, lineage, final population and (when
    the reference has them) the per-generation bodies in morphologies.bin, all exactly."""
    import numpy as np

    run, ref = Path(run), Path(ref)
    assert records(run) == records(ref)
    assert json.loads((run / "lineage.json").read_text()) == json.loads(
        (ref / "lineage.json").read_text())
    a, b = np.load(run / "final_population.npz"), np.load(ref / "final_population.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k])
    if (ref / "morphologies.bin").exists():
        assert (run / "morphologies.bin").read_bytes() == (ref / "morphologies.bin").read_bytes()


def kill_at(cmd: list[str], marker: str, env: dict) -> int:
    """Start ``cmd``, SIGKILL it as soon as a line containing ``marker`` is printed; return its exit
    code (-SIGKILL when the kill landed)."""
    import signal

    return signal_at(cmd, marker, env, signal.SIGKILL)[0]


def signal_at(cmd: list[str], marker: str, env: dict, signum: int,
              timeout: float = 300.0) -> tuple[int, str]:
    """Start ``cmd``, send it ``signum`` as soon as a line containing ``marker`` is printed and let
    it exit by itself (SIGKILL only after ``timeout`` s); return (exit code, all its output)."""
    import signal
    import subprocess

    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if marker in line:
                proc.send_signal(signum)
                break
        if signum == signal.SIGKILL:
            proc.kill()
        lines.append(proc.communicate(timeout=timeout)[0] or "")
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=60)
    return proc.returncode, "".join(lines)


def restored_pair(run, ref, generations: int):
    """The final POET states of a resumed run and its uninterrupted reference, restored from their
    checkpoints with the config the reference saved; asserts both stopped at ``generations`` and
    are equal leaf for leaf (tree, dtype, bits)."""
    import chex
    import jax

    from poetjax import checkpoint, poet, runfiles

    cfg = runfiles.config_from_dict(poet.POETConfig, runfiles.read_config(ref)["config"])
    template = poet.init(jax.random.PRNGKey(0), cfg)
    (s_run, g_run), (s_ref, g_ref) = (checkpoint.restore(d, template) for d in (run, ref))
    assert g_run == g_ref == generations
    chex.assert_trees_all_equal(s_run, s_ref, strict=True)
    return s_run, s_ref
