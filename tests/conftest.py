"""Test setup: a persistent JAX compilation cache so repeated runs (and subprocesses) skip compiles.

The default lives in the user's cache folder (``~/.cache/poetjax/jax``), not in the checkout, so a
fresh clone on a machine that ran the tests before reuses the compiled programs.
"""

import os

os.environ.setdefault("POETJAX_DEVICES", "1")  # the suite runs one device (in-process programs
# would otherwise give this process one host device per core); tests of the split set their own

from poetjax import compile_cache  # noqa: E402

compile_cache.enable()
