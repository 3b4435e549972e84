"""Test setup: a persistent JAX compilation cache so repeated runs (and subprocesses) skip compiles.

The default lives in the user's cache folder (``~/.cache/poetjax/jax``), not in the checkout, so a
fresh clone on a machine that ran the tests before reuses the compiled programs.
"""

import os
import resource

# XLA's compile passes recurse over deep expressions (the unrolled solver): give the main thread room
_soft, _hard = resource.getrlimit(resource.RLIMIT_STACK)
if _soft != resource.RLIM_INFINITY and (_hard == resource.RLIM_INFINITY or _hard > _soft):
    resource.setrlimit(resource.RLIMIT_STACK, (_hard if _hard != resource.RLIM_INFINITY
                                               else max(_soft, 512 << 20), _hard))

os.environ.setdefault("POETJAX_DEVICES", "1")  # the suite runs one device (in-process programs
# would otherwise give this process one host device per core); tests of the split set their own

from poetjax import compile_cache  # noqa: E402

# Read-only in this process: jaxlib 0.10's CPU executable serialisation (the cache write) segfaulted
# in a long suite process after a few hundred compiles (never in a short one). The programs the
# CLI tests start as subprocesses still write the cache, and this process reads what they wrote.
compile_cache.enable(write=False)
