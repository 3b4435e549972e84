"""The persistent compilation cache every program and the tests share.

XLA's compiled programs go to ``$JAX_COMPILATION_CACHE_DIR`` (default ``~/.cache/poetjax/jax``, or
``$XDG_CACHE_HOME/poetjax/jax``), so a second start of a run, a ``--resume`` or a fresh clone on the
same machine skips the 30-50 s compiles. Tracing is not cached by XLA: ``poetjax.programs`` keeps
serialised (``jax.export``) generation programs under the same folder for that.
"""

from __future__ import annotations

import os
from pathlib import Path

from poetjax import compile_log

ENV = "JAX_COMPILATION_CACHE_DIR"
MIN_COMPILE_SECS = 1.0  # programs that compile faster are not worth a disk entry


def directory() -> Path:
    """The cache folder: ``$JAX_COMPILATION_CACHE_DIR`` or ``$XDG_CACHE_HOME|~/.cache``/poetjax/jax."""
    if os.environ.get(ENV):
        return Path(os.environ[ENV])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "poetjax" / "jax"


def enable(path: str | os.PathLike | None = None) -> Path:
    """Point jax's persistent compilation cache at ``path`` (default ``directory()``); returns it.
    Safe to call more than once and after jax has started."""
    import jax

    where = Path(path) if path is not None else directory()
    os.environ.setdefault(ENV, str(where))
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECS)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    compile_log.start_from_env()  # $POETJAX_COMPILE_LOG: a ledger of what this process compiles
    return where
