"""Suite scores kept on disk, each under the SHA-256 of everything that determines it.

Scoring a study's final populations in its suites takes hours on a CPU, so the report keeps every
run's scores (``REPORT/scores/<run>.<suite>.npz``) and a report that is killed, or run again,
scores only what it does not hold. A stored result is used only when its digest matches: the
scoring program's StableHLO (physics, horizon, rollouts, device split, chunking), the bytes of its
inputs (rollout keys, weights, legs, environments) and the machine (``machine``: XLA compiles for
the host's CPU, so another CPU model or vector extension gives other round-off). Anything else,
a missing, unreadable or other-digest file, is scored again and written over.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import jax
import numpy as np

from poetjax import runfiles


def machine() -> dict:
    """What the scores' round-off depends on beyond the program: CPU, vector extension, jax."""
    import jaxlib

    h = runfiles.host()
    return {"cpu": h["cpu"], "vector_isa": h["vector_isa"], "machine": h["machine"],
            "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "backend": jax.default_backend(), "devices": jax.device_count()}


def digest(program_text: str, inputs, host: dict | None = None) -> str:
    """SHA-256 hex of a program's text, every leaf of ``inputs`` (dtype, shape and bytes, in tree
    order) and ``host`` (default ``machine()``)."""
    h = hashlib.sha256(program_text.encode())
    for leaf in jax.tree.leaves(inputs):
        a = np.asarray(leaf)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr(sorted((host if host is not None else machine()).items())).encode())
    return h.hexdigest()


def load(path, want: str) -> tuple[np.ndarray | None, str]:
    """(scores, why): the scores stored at ``path`` if its digest is ``want``, else (None, the
    reason: missing, unreadable, or another digest). Never raises for a bad file."""
    path = Path(path)
    if not path.exists():
        return None, "not stored"
    try:
        with np.load(path, allow_pickle=False) as z:
            got, scores = str(z["digest"]), np.asarray(z["scores"])
    except Exception as e:  # noqa: BLE001 - a damaged file is scored again, never trusted
        return None, f"unreadable ({type(e).__name__}: {e})"
    if got != want:
        return None, f"stored for another program, input or machine (digest {got[:12]} != {want[:12]})"
    return scores, "stored"


def save(path, want: str, scores) -> None:
    """Write ``scores`` under digest ``want`` to ``path`` atomically (``runfiles.save_npz_atomic``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    runfiles.save_npz_atomic(path, {"digest": np.array(want), "scores": np.asarray(scores)})
