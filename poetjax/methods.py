"""The method protocol and the ``METHODS`` registry: POET, Static and RRI behind one interface.

A method is found by name in ``METHODS`` (``"static"``, ``"rri"``, ``"poet"``), never by probing
its state or module for attributes. Each entry is a ``MethodEntry`` around the method's own
namespace (``poetjax.poet``, ``curricula.Static``, ``curricula.RRI``) that adds what the run
library, ``seeds``, ``programs`` and ``sharding`` need to know about it: its ``schedule`` (POET's
periodic pieces; None for a curriculum, whose every generation is the same program) and
``pop_axis`` (where the individual axis is in ``state.pop``'s leaves: 1 behind POET's pair axis,
0 for a curriculum's one population) and ``key_id`` (its run key's ``fold_in`` data). ``entry(x)``
takes a name, an entry or a method namespace; a run resolves its method once and passes the entry.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Hashable, Protocol, runtime_checkable

import jax

from poetjax import curricula, poet
from poetjax.ga import EvalFn


@runtime_checkable
class Method(Protocol):
    """What a run does with a method (states are flax pytrees with ``generation`` () int32 and
    ``pop``, the agent populations; ``metrics`` a dict of arrays)."""

    name: str
    Config: type  # frozen, hashable config dataclass (``ga``, ``es``, ``optimizer``, ``budget``)
    pop_axis: int  # the individual axis of ``state.pop``'s leaves

    def init(self, key: jax.Array, cfg) -> Any: ...

    def schedule(self, state, cfg) -> Hashable | None: ...

    def step(self, state, cfg, eval_fn: EvalFn, dispatch: Hashable | None = None) -> tuple: ...

    def evaluations(self, state) -> jax.Array: ...

    def to_json(self, state, metrics: dict) -> dict: ...

    def lineage(self, state) -> dict: ...

    def final_arrays(self, state) -> dict: ...

    def progress(self, metrics: dict) -> str: ...


@dataclasses.dataclass(frozen=True)
class MethodEntry:
    """A registered method: ``impl`` (its namespace) with the ``Method`` protocol's interface."""

    name: str
    impl: Any
    pop_axis: int
    scheduled: bool  # whether ``impl.step`` takes a ``dispatch`` from ``impl.schedule``
    key_id: int  # fold_in data of the method's run key (``poetjax.run.presets.method_key``)

    @property
    def Config(self) -> type:  # noqa: N802 - the protocol's name for the config class
        return self.impl.Config

    def init(self, key, cfg):
        return self.impl.init(key, cfg)

    def schedule(self, state, cfg):
        """POET: the dispatch of the step from concrete ``state`` (which periodic pieces run, how
        many pair slots are computed; a leading seed axis allowed); else None."""
        return self.impl.schedule(state, cfg) if self.scheduled else None

    def split(self, dispatch) -> bool:
        """Whether a runner runs the step of ``dispatch`` as two programs: POET's creation,
        ``impl.periodic`` then ``impl.finish`` at ``impl.training_dispatch`` (the pair slots active
        after it); a curriculum's step never."""
        return self.scheduled and self.impl.split(dispatch)

    def step(self, state, cfg, eval_fn, dispatch=None):
        """One generation (jittable with ``cfg``, ``eval_fn`` and ``dispatch`` static)."""
        if dispatch is None:
            return self.impl.step(state, cfg, eval_fn)
        return self.impl.step(state, cfg, eval_fn, dispatch=dispatch)

    def evaluations(self, state):
        return self.impl.evaluations(state)

    def to_json(self, state, metrics: dict) -> dict:
        return self.impl.to_json(state, metrics)

    def lineage(self, state) -> dict:
        return self.impl.lineage(state)

    def final_arrays(self, state) -> dict:
        return self.impl.final_arrays(state)

    def progress(self, metrics: dict) -> str:
        return self.impl.progress(metrics)


METHODS = {
    "static": MethodEntry("static", curricula.Static, pop_axis=0, scheduled=False, key_id=0),
    "rri": MethodEntry("rri", curricula.RRI, pop_axis=0, scheduled=False, key_id=1),
    "poet": MethodEntry("poet", poet, pop_axis=1, scheduled=True, key_id=2),
}
NAMES = tuple(sorted(METHODS))


def entry(method) -> MethodEntry:
    """The registered entry of ``method``: a name, a ``MethodEntry`` or a method's namespace
    (``poetjax.poet``, ``curricula.Static``); ValueError naming the allowed ones otherwise."""
    if isinstance(method, MethodEntry):
        return method
    if isinstance(method, str) and method in METHODS:
        return METHODS[method]
    for e in METHODS.values():
        if method is e.impl:
            return e
    raise ValueError(f"method = {method!r} is invalid: must be one of {list(NAMES)} (by name or "
                     f"namespace)")
