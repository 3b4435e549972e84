"""The agent-optimiser protocol shared by POET, Static and RRI: the GA (paper) or OpenAI-ES (Wang et al.).

A method config has ``optimizer`` ("ga", the default, or "es") and one config per optimiser
(``ga: GAConfig``, ``es: ESConfig``); ``of(cfg)`` returns ``(Optimizer, its config)``. An optimiser
is a namespace of pure functions over its agent state (a ``ga.Population`` or an ``es.ESState``;
both have ``weights (P, 2720)``, ``legs (P, 8)``, ``fitness (P,)``, P = 1 for ES)::

    init(key, ocfg) -> state                  a fresh agent state
    pad(ocfg) -> state                        the state of an unused POET slot (all-zero weights)
    generation(key, state, env_params, ocfg, eval_fn) -> (state, ga.GenStats)  (nonfinite counted
                                              from the one ``Evaluation`` type, ``ga.eval_with_nonfinite``)
    score(key, state, env_params, eval_fn, top_k=None) -> (score (), evaluations () int32)
    reset(state, ocfg) -> state               applied to an agent POET copies into another pair
    evaluations_per_generation(ocfg) -> int   (GA 2P, ES 2K + 1)
    evaluations_per_score(ocfg, top_k) -> int (GA P or top_k, ES 1)

``generation`` and ``score`` are jittable (``ocfg`` and ``eval_fn`` static) and vmappable over a pair
axis. The GA entries are exactly the functions POET/Static/RRI called before ES existed, so GA runs
are bit-identical.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp

from poetjax import es, ga, morphology, policy
from poetjax.ga import EvalFn

NAMES = ("ga", "es")
Evaluation = ga.Evaluation  # every optimiser's evaluation: (fitness (P,) float32, nonfinite ())


@runtime_checkable
class Optimizer(Protocol):
    """An agent optimiser: a namespace of pure functions over its agent state (see above);
    ``OPTIMIZERS`` holds the GA and ES, looked up by a method config's ``optimizer`` name."""

    name: str

    def init(self, key: jax.Array, ocfg) -> Any: ...

    def pad(self, ocfg) -> Any: ...

    def generation(self, key: jax.Array, state, env_params, ocfg,
                   eval_fn: EvalFn) -> tuple[Any, ga.GenStats]: ...

    def score(self, key: jax.Array, state, env_params, eval_fn: EvalFn,
              top_k: int | None = None) -> tuple[jax.Array, jax.Array]: ...

    def reset(self, state, ocfg) -> Any: ...

    def evaluations_per_generation(self, ocfg) -> int: ...

    def evaluations_per_score(self, ocfg, top_k: int | None = None) -> int: ...


class GA:
    """The paper's GA (``poetjax.ga``) as an optimiser."""

    name = "ga"
    init = staticmethod(ga.init)
    generation = staticmethod(ga.generation)

    @staticmethod
    def pad(cfg: ga.GAConfig) -> ga.Population:
        """All-zero weights, default legs, fitness -inf."""
        p = cfg.pop_size
        return ga.Population(weights=jnp.zeros((p, policy.NUM_WEIGHTS), jnp.float32),
                             legs=jnp.tile(jnp.asarray(morphology.DEFAULT_LEGS), (p, 1)),
                             fitness=jnp.full((p,), -jnp.inf, jnp.float32))

    @staticmethod
    def score(key: jax.Array, pop: ga.Population, env_params: Any, eval_fn: EvalFn,
              top_k: int | None = None) -> tuple[jax.Array, jax.Array]:
        """Best fresh fitness among the ``top_k`` individuals with the highest stored fitness (all
        by default), one ``eval_fn`` call; (score (), evaluations ()). NaN counts as -inf."""
        k = pop.fitness.shape[0] if top_k is None else int(top_k)
        if k == pop.fitness.shape[0]:
            w, l = pop.weights, pop.legs
        else:
            idx = jax.lax.top_k(pop.fitness, k)[1]
            w, l = pop.weights[idx], pop.legs[idx]
        f = jnp.asarray(eval_fn(key, w, l, env_params), jnp.float32)
        f = jnp.where(jnp.isnan(f), -jnp.inf, f)
        return f.max(), jnp.int32(k)

    @staticmethod
    def reset(pop: ga.Population, cfg: ga.GAConfig) -> ga.Population:
        return pop

    @staticmethod
    def evaluations_per_generation(cfg: ga.GAConfig) -> int:
        return 2 * cfg.pop_size

    @staticmethod
    def evaluations_per_score(cfg: ga.GAConfig, top_k: int | None = None) -> int:
        return cfg.pop_size if top_k is None else int(top_k)


class ES:
    """OpenAI-ES on the controller with a fixed body (``poetjax.es``) as an optimiser."""

    name = "es"
    init = staticmethod(es.init)
    pad = staticmethod(es.pad)
    generation = staticmethod(es.generation)
    score = staticmethod(es.score)
    reset = staticmethod(es.reset)
    evaluations_per_generation = staticmethod(es.evaluations_per_generation)
    evaluations_per_score = staticmethod(es.evaluations_per_score)


OPTIMIZERS = {"ga": GA, "es": ES}


def get(name: str):
    if name not in OPTIMIZERS:
        raise ValueError(f"optimizer = {name!r} is invalid: must be one of {NAMES}")
    return OPTIMIZERS[name]


def of(cfg):
    """(the optimiser namespace, its config) of a method config with ``optimizer``, ``ga``, ``es``."""
    opt = get(cfg.optimizer)
    return opt, {"ga": cfg.ga, "es": cfg.es}[opt.name]


def check(name: str, cfg, owner: str) -> None:
    """Validate a method config's optimiser fields (raises ValueError naming the field)."""
    if name not in OPTIMIZERS:
        raise ValueError(f"{owner}.optimizer = {name!r} is invalid: must be one of {NAMES}")
    if not isinstance(cfg.es, es.ESConfig):
        raise ValueError(f"{owner}.es = {cfg.es!r} is invalid: must be a poetjax.es.ESConfig")
