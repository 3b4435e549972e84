"""Generation programs kept across processes: traced once, then loaded (``jax.export``).

XLA's persistent cache skips compiling on a second start, not tracing: tracing brax's dynamics
inside a GA generation takes 20-40 s on a CPU. ``Program`` exports a jitted function of a pytree to
StableHLO on its first call, stores it (with its output tree) under ``compile_cache.directory() /
"exported"``, and on a later start of the same program deserialises it instead of tracing; the
compiled code then comes from the persistent cache. A program is keyed by everything its code
depends on: the caller's key (method, config fingerprint, evaluation, schedule), the input tree,
shapes and dtypes, the device count and backend, the jax / jaxlib / brax versions and a digest of
poetjax's own source. Calling a loaded program gives the same bits as the traced one (same HLO).

Any failure to export or to read a stored program falls back to plain tracing (a stored program that
cannot be read is replaced), so the cache can only save time, never change a result or stop a run.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import tempfile
from importlib import metadata
from pathlib import Path

import jax

from poetjax import compile_cache

SUBDIR = "exported"


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-256 of poetjax's source files and the versions of the packages its programs come from."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    for pkg in ("jax", "jaxlib", "brax"):
        try:
            h.update(f"{pkg}={metadata.version(pkg)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{pkg}=none".encode())
    return h.hexdigest()


def _signature(key: str, leaves, tree) -> str:
    h = hashlib.sha256()
    h.update(code_digest().encode())
    h.update(key.encode())
    h.update(str(tree).encode())
    for x in leaves:
        h.update(f"{getattr(x, 'shape', ())}{getattr(x, 'dtype', type(x).__name__)};".encode())
    h.update(f"{jax.default_backend()}:{jax.device_count()}:{jax.process_count()}".encode())
    return h.hexdigest()[:32]


class Program:
    """``fn(*args) -> outputs`` (pytrees of arrays) compiled once per process and traced once per
    machine: the first call exports it (or loads a stored export), later calls reuse it.

    ``status`` is "loaded" (from the cache), "traced" (exported now) or "plain" (not exportable:
    plain ``jax.jit``) after the first call, None before."""

    def __init__(self, fn, key: str, directory: Path | None = None):
        self.fn, self.key = fn, key
        self.directory = directory
        self.status: str | None = None
        self._call = None
        self._out_tree = None
        self._sharding = None

    def path(self, leaves, tree) -> Path:
        base = self.directory or compile_cache.directory().parent / SUBDIR  # beside jax's cache
        return Path(base) / f"{_signature(self.key, leaves, tree)}.bin"

    def __call__(self, *args):
        leaves, tree = jax.tree.flatten(args)
        if self._call is None:
            self._prepare(leaves, tree)
        if self._out_tree is None:  # plain jit
            return self._call(*args)
        if self._sharding is not None:  # committed like the outputs: one compile, not two
            leaves = jax.device_put(leaves, self._sharding)
        return jax.tree.unflatten(self._out_tree, self._call(*leaves))

    def _prepare(self, leaves, tree) -> None:
        path = self.path(leaves, tree)
        try:
            exp, out_tree = _load(path)
            self.status = "loaded"
        except (OSError, ValueError, pickle.UnpicklingError, EOFError, KeyError, TypeError,
                AttributeError):
            exp = out_tree = None
        if exp is None:
            try:
                exp, out_tree = self._export(leaves, tree)
                _store(path, exp, out_tree)
                self.status = "traced"
            except Exception:  # noqa: BLE001 - e.g. a custom call jax.export refuses: plain jit
                exp = None
        if exp is None:
            self.status = "plain"
            self._call = jax.jit(self.fn)
            return
        n = exp.nr_devices
        # inputs are committed like the outputs, so the first call (a fresh, uncommitted state)
        # and the later ones (the last call's committed outputs) lower to the same program: left
        # uncommitted, the first call's lowering differed and every start compiled it twice
        if n > 1:  # split over devices (shard_map inside): run on the first n, state replicated
            from jax.sharding import Mesh, NamedSharding, PartitionSpec

            where = NamedSharding(Mesh(jax.devices()[:n], ("d",)), PartitionSpec())
        else:
            where = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        self._call = jax.jit(exp.call, in_shardings=where, out_shardings=where)
        self._sharding = where
        self._out_tree = out_tree

    def _export(self, leaves, tree):
        box = {}

        def flat(*lv):
            out = self.fn(*jax.tree.unflatten(tree, lv))
            out_leaves, box["tree"] = jax.tree.flatten(out)
            return out_leaves

        specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
        exp = jax.export.export(jax.jit(flat))(*specs)
        return exp, box["tree"]


def _load(path: Path):
    blob = pickle.loads(path.read_bytes())
    return jax.export.deserialize(bytearray(blob["exported"])), blob["out_tree"]


def _store(path: Path, exp, out_tree) -> None:
    """Write atomically (a concurrent reader sees the old file or the new one, never a part)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = pickle.dumps({"exported": bytes(exp.serialize()), "out_tree": out_tree})
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except OSError:
        Path(tmp).unlink(missing_ok=True)  # a read-only cache only costs the next start a trace


_MEMO: dict = {}


def program(key: str, make_fn) -> Program:
    """The process's one ``Program`` for ``key`` (``make_fn()`` builds its function on first use), so
    repeated runs in one process (a study, the tests) reuse its compiled code."""
    if key not in _MEMO:
        _MEMO[key] = Program(make_fn(), key)
    return _MEMO[key]


def generation_step(method, cfg, eval_fn, key: str):
    """``state -> (state, metrics)``: one generation of ``method`` (Static, RRI or POET) as stored
    programs, one per POET schedule (which periodic pieces run; ``method.schedule``); a split step
    (POET's creation: ``method.split``) as two, the second for the pair slots active after the
    first. ``key`` names the config (not the seed: one program serves every seed of a config)."""
    from poetjax import methods

    method = methods.entry(method)
    name = f"{key}|{getattr(eval_fn, '__name__', eval_fn)}"

    def first_key(dispatch) -> str:
        """The stored name of the first (or only) program of ``dispatch``'s step."""
        return f"{name}|{dispatch}" + ("|periodic" if method.split(dispatch) else "")

    def step(state):
        dispatch = method.schedule(state, cfg)
        if not method.split(dispatch):
            return program(first_key(dispatch),
                           lambda: lambda s: method.step(s, cfg, eval_fn, dispatch))(state)
        impl = method.impl
        state, t_info, c_info = program(first_key(dispatch), lambda: lambda s: (
            impl.periodic(s, cfg, eval_fn, dispatch)))(state)
        second = impl.training_dispatch(state, dispatch, cfg)
        return program(f"{name}|{second}|finish", lambda: lambda s, t, c: (
            impl.finish(s, t, c, cfg, eval_fn, second)))(state, t_info, c_info)

    def pending(state) -> str | None:
        """What the next generation's program costs before it runs: None (this process has run it
        already), "stored" (loaded from the cache) or "new" (traced and compiled now); a split
        step's first program."""
        k = first_key(method.schedule(state, cfg))
        if k in _MEMO and _MEMO[k].status is not None:
            return None
        leaves, tree = jax.tree.flatten((state,))
        return "stored" if Program(None, k).path(leaves, tree).is_file() else "new"

    step.pending = pending
    return step
