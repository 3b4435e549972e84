"""A ledger of the XLA programs a process builds: one JSON line per compile (or cache load).

Set ``POETJAX_COMPILE_LOG=<file>`` and every program that enables the compilation cache
(``compile_cache.enable``: the CLIs, the report, the bench, the test suite's conftest) appends, for
each XLA program it compiles or loads, ``{"pid", "program", "seconds", "cache_hit", "trace_s",
"lower_s"}`` to that file, with ``"test"`` under pytest (``trace_s``, ``lower_s``: the tracing and
lowering this thread did since its previous build, nested functions included).
``python -m experiments.compiles <file>`` tabulates it: how many distinct programs a run builds,
and which of them cost the time. ``recording()`` collects the same records in memory for a block
of code (the bench's per-section compile seconds), its listeners removed when the block ends.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading

ENV = "POETJAX_COMPILE_LOG"
_TRACE = "/jax/core/compile/jaxpr_trace_duration"
_LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_COMPILE = "/jax/core/compile/backend_compile_duration"
_HIT = "/jax/compilation_cache/cache_hits"

_lock = threading.Lock()
_started: str | None = None


def _listeners(sink):
    """(on_event, on_duration): jax.monitoring listeners that pass ``sink`` one record per XLA
    program built, with the trace / lowering seconds and cache hit of the thread that built it
    (their own per-thread state, so several sets of listeners do not steal each other's)."""
    pending: dict = {}  # per thread: trace / lowering seconds and cache hit of the program it builds

    def fresh() -> dict:
        return {"trace_s": 0.0, "lower_s": 0.0, "cache_hit": False}

    def on_event(event: str, **_):
        if event == _HIT:
            pending.setdefault(threading.get_ident(), fresh())["cache_hit"] = True

    def on_duration(event: str, secs: float, fun_name: str = "?", **_):
        if event in (_TRACE, _LOWER):
            p = pending.setdefault(threading.get_ident(), fresh())
            p["trace_s" if event == _TRACE else "lower_s"] += secs
        elif event == _COMPILE:
            p = pending.pop(threading.get_ident(), None) or fresh()
            rec = {"pid": os.getpid(), "program": fun_name, "seconds": round(secs, 4),
                   "cache_hit": p["cache_hit"], "trace_s": round(p["trace_s"], 4),
                   "lower_s": round(p["lower_s"], 4)}
            if os.environ.get("PYTEST_CURRENT_TEST"):  # which test built it (subprocesses inherit it)
                rec["test"] = os.environ["PYTEST_CURRENT_TEST"].rsplit(" (", 1)[0]
            sink(rec)

    return on_event, on_duration


def start(path: str | os.PathLike) -> None:
    """Append this process's compiles to ``path`` from now on (once per process; a second call
    with another path is refused)."""
    global _started
    path = os.fspath(path)
    with _lock:
        if _started is not None:
            if _started != path:
                raise ValueError(f"{ENV}: this process already logs to {_started!r}, not {path!r}")
            return
        _started = path
    from jax import monitoring

    def write(rec: dict) -> None:
        with _lock, open(path, "a") as f:  # one short write per line: safe across processes
            f.write(json.dumps(rec) + "\n")

    on_event, on_duration = _listeners(write)
    monitoring.register_event_listener(on_event)
    monitoring.register_event_duration_secs_listener(on_duration)


@contextlib.contextmanager
def recording():
    """``with recording() as records:``: every XLA program this process builds inside the block
    appended to ``records`` (a list; ``start``'s records), beside any ledger file."""
    from jax import monitoring

    records: list[dict] = []
    on_event, on_duration = _listeners(records.append)
    monitoring.register_event_listener(on_event)
    monitoring.register_event_duration_secs_listener(on_duration)
    try:
        yield records
    finally:
        monitoring.unregister_event_listener(on_event)
        monitoring.unregister_event_duration_listener(on_duration)


def start_from_env() -> str | None:
    """``start($POETJAX_COMPILE_LOG)`` where it is set; returns the path or None."""
    path = os.environ.get(ENV)
    if path:
        start(path)
    return path or None


def read(path: str | os.PathLike) -> list[dict]:
    """The ledger's records, in the order written."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def summarise(records: list[dict]) -> list[dict]:
    """Per program name: builds (compiles + cache loads), compiles, cache hits, seconds compiling,
    seconds tracing + lowering; dearest first."""
    by: dict[str, dict] = {}
    for r in records:
        s = by.setdefault(r["program"], {"program": r["program"], "builds": 0, "compiles": 0,
                                         "cache_hits": 0, "compile_s": 0.0, "trace_lower_s": 0.0})
        s["builds"] += 1
        s["cache_hits" if r["cache_hit"] else "compiles"] += 1
        s["compile_s"] += 0.0 if r["cache_hit"] else r["seconds"]
        s["trace_lower_s"] += r["trace_s"] + r["lower_s"]
    return sorted(by.values(), key=lambda s: -(s["compile_s"] + s["trace_lower_s"]))


def totals(rows: list[dict], digits: int = 1) -> dict:
    """``summarise`` rows added up: builds, compiles, cache hits, and the seconds compiling and
    tracing + lowering (rounded to ``digits``)."""
    return {"builds": sum(s["builds"] for s in rows), "compiles": sum(s["compiles"] for s in rows),
            "cache_hits": sum(s["cache_hits"] for s in rows),
            "compile_s": round(sum(s["compile_s"] for s in rows), digits),
            "trace_lower_s": round(sum(s["trace_lower_s"] for s in rows), digits)}
