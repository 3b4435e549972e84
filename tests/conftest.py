"""Test setup: a persistent JAX compilation cache so repeated runs (and subprocesses) skip compiles.

The default lives in the user's cache folder (``~/.cache/poetjax/jax``), not in the checkout, so a
fresh clone on a machine that ran the tests before reuses the compiled programs.
"""

import os
import pathlib

_default = pathlib.Path(os.environ.get("XDG_CACHE_HOME", pathlib.Path.home() / ".cache"))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_default / "poetjax" / "jax"))

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
