"""The persistent compilation cache every program and the tests share.

XLA's compiled programs go to ``$JAX_COMPILATION_CACHE_DIR`` (default ``~/.cache/poetjax/jax``, or
``$XDG_CACHE_HOME/poetjax/jax``), so a second start of a run, a ``--resume`` or a fresh clone on the
same machine skips the 30-50 s compiles. Tracing is not cached by XLA: ``poetjax.programs`` keeps
serialised (``jax.export``) generation programs under the same folder for that.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "JAX_COMPILATION_CACHE_DIR"
MIN_COMPILE_SECS = 1.0  # programs that compile faster are not worth a disk entry
NEVER_SECS = 1e9  # a compile-time floor no program reaches: the cache is read, never written
_read_only = False  # latched by enable(write=False): a later enable() in this process keeps it


def directory() -> Path:
    """The cache folder: ``$JAX_COMPILATION_CACHE_DIR`` or ``$XDG_CACHE_HOME|~/.cache``/poetjax/jax."""
    if os.environ.get(ENV):
        return Path(os.environ[ENV])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "poetjax" / "jax"


def enable(path: str | os.PathLike | None = None, *, write: bool = True) -> Path:
    """Point jax's persistent compilation cache at ``path`` (default ``directory()``); returns it.
    ``write=False`` only reads entries other processes wrote, for the rest of this process (a
    program's own ``enable()`` started in-process keeps it; see tests/conftest.py for why).
    Safe to call more than once and after jax has started."""
    import jax

    global _read_only
    _read_only = _read_only or not write
    where = Path(path) if path is not None else directory()
    os.environ.setdefault(ENV, str(where))
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      NEVER_SECS if _read_only else MIN_COMPILE_SECS)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return where
