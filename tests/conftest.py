"""Test setup: a persistent JAX compilation cache so repeated runs (and subprocesses) skip compiles.

The default lives in the user's cache folder (``~/.cache/poetjax/jax``), not in the checkout, so a
fresh clone on a machine that ran the tests before reuses the compiled programs.
"""

from poetjax import compile_cache

compile_cache.enable()
