"""Test setup: a persistent JAX compilation cache so repeated runs (and subprocesses) skip compiles.

The default lives in the user's cache folder (``~/.cache/poetjax/jax``), not in the checkout, so a
fresh clone on a machine that ran the tests before reuses the compiled programs.
"""

import gc
import os
import resource

import pytest

# XLA's compile passes recurse over deep expressions (the unrolled solver): give the main thread room
_soft, _hard = resource.getrlimit(resource.RLIMIT_STACK)
if _soft != resource.RLIM_INFINITY and (_hard == resource.RLIM_INFINITY or _hard > _soft):
    resource.setrlimit(resource.RLIMIT_STACK, (_hard if _hard != resource.RLIM_INFINITY
                                               else max(_soft, 512 << 20), _hard))

from runhelpers import LESS_OPTIMISED, xla_flags  # noqa: E402 (tests/ is on sys.path: pytest's rootdir conftest)

os.environ["XLA_FLAGS"] = xla_flags(base=os.environ.get("XLA_FLAGS", ""))  # before jax starts
os.environ.setdefault(LESS_OPTIMISED, "1")  # XLA at -O0 (runhelpers; subprocesses inherit it)
os.environ.setdefault("POETJAX_DEVICES", "1")  # the suite runs one device (in-process programs
# would otherwise give this process one host device per core); tests of the split set their own

import jax  # noqa: E402

from poetjax import compile_cache  # noqa: E402

compile_cache.enable()


MAX_WORKERS = 4  # each worker compiles on its own and can hold 2-4 GB: 4 fit a 24 GiB machine


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts): one worker per core this process may run on (its CPU
    affinity, not the host's count), at most ``MAX_WORKERS``."""
    from poetjax import devices

    return max(1, min(devices.cores(), MAX_WORKERS))


# The dearest files (seconds cold, 2 workers: docs/history.md), sent to the workers first: with a
# file per worker (``--dist loadfile``) a dear file started last leaves the other worker idle.
DEAREST_FIRST = ("test_scale.py", "test_queue.py", "test_bench.py", "test_brax_env.py",
                 "test_parity.py", "test_es.py")


def pytest_collection_modifyitems(config, items):
    """The files of ``DEAREST_FIRST`` ahead of the others, in that order; the rest as collected
    (a stable sort, so the order within a file stays)."""
    rank = {name: i for i, name in enumerate(DEAREST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every compiled program after each test file. Each CPU executable holds a few memory
    mappings; a whole suite in one process otherwise piles up thousands of them and jaxlib 0.10
    segfaulted compiling or serialising late in the run (never in a file run alone). Programs a
    later file needs again come back from the persistent cache."""
    yield
    jax.clear_caches()
    gc.collect()


OPT_FLAG = "jax_disable_most_optimizations"  # jax's flag behind runhelpers.LESS_OPTIMISED


@pytest.fixture(autouse=True)
def _optimised(request):
    """A test marked ``optimized`` compiles with XLA's default optimisation, as runs do, where the
    suite compiles at -O0 (runhelpers.LESS_OPTIMISED): its programs run long enough to pay for
    the slower compile, or it checks that two programs agree bit for bit, which the optimised
    code of those programs does and -O0 code does not (their float32 round-off differs). Its
    subprocesses inherit the setting."""
    if request.node.get_closest_marker("optimized") is None:
        yield
        return
    before, env_before = jax.config.read(OPT_FLAG), os.environ.get(LESS_OPTIMISED)
    jax.config.update(OPT_FLAG, False)
    os.environ[LESS_OPTIMISED] = "0"
    jax.clear_caches()  # jit's own cache is not keyed on the flag: drop this file's -O0 programs
    try:
        yield
    finally:
        jax.clear_caches()
        jax.config.update(OPT_FLAG, before)
        if env_before is None:
            os.environ.pop(LESS_OPTIMISED, None)
        else:
            os.environ[LESS_OPTIMISED] = env_before
